"""A run, from its configuration to its folder: the orchestration layer every command goes through.

    config      `RunConfig` (data, model, train, federation, drive, runtime), read back from a run folder,
                what a resume may change, and the data a run trains on (its episode splits)
    resources   what a run needs of the machine, checked before anything is allocated or written
    folder      the run folder: one writer at a time, no silent overwrite, a status that says how it ended
    pipeline    a run end to end: train every model (CLL, SFL or DFL; DAgger), evaluate, drive, save, report
    ranks       the same run inside a torchrun rank other than 0 (that rank's silo only)

Federated training itself (`ltfed.federated.run.train_federated`) and centralised training
(`ltfed.train.loop.train_model`) are libraries below this layer: they never import it.
"""
