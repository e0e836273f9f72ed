"""The paper's tables as reproducible experiments: `ltfed experiment table1|table2|table3|decomposition`.

* `presets`: the federated methods (FedAvg, FedProx, STAR, MATCHA, MBST, ring-DPASGD) as named
  combinations of scenario + algorithm + overlay, the tables as data (a table is a list of cells,
  a cell is (row label, column label, model, method, config overrides)) and the budgets.
* `runner`: every cell × seed is one `pipeline.run_models` run directory; finished cells are
  skipped on rerun, interrupted ones resume; per-cell mean ± std over the seeds.
* `report`: the Markdown table, CSV, JSON and PNG plots under `runs/experiments/<name>/<budget>/`.
The `ltfed experiment` command is `ltfed.cli.experiments`.
"""
