"""`ltfed flower ...`: the files a Flower deployment needs, written without the internet.

    ltfed flower app DIR --config run.json --silos N --results RESULTS --node-keys KEYS
                     [--test-data KIND:PATH] [--val-data KIND:PATH] [--set k=v]
        the Flower app folder for `flwr run DIR <connection>`: pyproject.toml (run config baked in,
        with the fingerprints of KEYS/node<i>.pub: the server admits only those SuperNodes, each as
        silo i; `--insecure-no-node-auth` instead admits any SuperNode that reaches the SuperLink)
        and a two-line module re-exporting `ltfed.federated.flower.app`'s apps; prints the
        environment the SuperLink and SuperNodes need (`flower_env`). Resume a killed run with
        `flwr run DIR <connection> -c resume=true` (the state is saved every
        federation.monitor.checkpoint_every rounds)
    ltfed flower certs DIR [--name HOST ...]
        a CA and a SuperLink certificate for TLS (openssl): ca.crt, server.pem, server.key
    ltfed flower keys DIR N
        N SuperNode key pairs (ssh-keygen, ECDSA P-384): DIR/node<i> and DIR/node<i>.pub
    ltfed flower connection FLWR_HOME NAME ADDRESS --ca ca.crt
        the `flwr` CLI's connection to a SuperLink ($FLWR_HOME/config.toml), TLS checked against
        ca.crt (`--insecure-plaintext` instead: no TLS, for loopback tests only)

The files are written by `ltfed.federated.flower.files`; nothing here imports torch or flwr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ltfed.errors import ConfigError
from ltfed.federated.flower import GRID_POLL_S
from ltfed.federated.flower.files import (flower_env, make_certificates, make_node_key, read_node_keys, write_app,
                                          write_connection)


def cmd_flower(args) -> int:
    if args.flower_command == "app":
        from ltfed.cli.common import run_config_from_args
        from ltfed.config import to_dict

        run = run_config_from_args(args)
        if run.federation.scenario != "sfl" or run.federation.rounds < 1:
            raise ConfigError("ltfed flower app: set federation.scenario=sfl and federation.rounds >= 1 "
                              "(--set federation.scenario='\"sfl\"' --set federation.rounds=10)")
        if args.node_keys and args.insecure_no_node_auth:
            raise ConfigError("ltfed flower app: --node-keys and --insecure-no-node-auth exclude each other")
        if not args.node_keys and not args.insecure_no_node_auth:
            raise ConfigError("ltfed flower app: no SuperNode authentication: pass --node-keys DIR (node<i>.pub of "
                              "`ltfed flower keys DIR N`, silo i's key) or --insecure-no-node-auth to let any "
                              "SuperNode that reaches the SuperLink join as a vehicle")
        keys = read_node_keys(Path(args.node_keys), args.silos) if args.node_keys else None
        path = write_app(Path(args.dir), to_dict(run), out=Path(args.results), silos=args.silos,
                         test_data=args.test_data or "", val_data=args.val_data or "", wait_s=args.wait,
                         poll_s=args.poll, node_keys=keys,
                         insecure_no_node_auth=args.insecure_no_node_auth, drop_silent=args.drop_silent)
        if keys is None:
            print("ltfed flower app: warning: --insecure-no-node-auth: any SuperNode that reaches the SuperLink "
                  "can join this run as a vehicle", file=sys.stderr)
        print(f"wrote {path}; start the SuperLink and every SuperNode with\n    {flower_env()}\n"
              f"in their environment, then run it with: flwr run {args.dir} <connection> --stream")
    elif args.flower_command == "certs":
        paths = make_certificates(Path(args.dir), tuple(args.name), tuple(args.ip))
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    elif args.flower_command == "keys":
        if args.n < 1:
            raise ConfigError(f"ltfed flower keys: N is the number of vehicles (key pairs) to make, at least 1; "
                              f"got {args.n}")
        for i in range(args.n):
            print(f"wrote {make_node_key(Path(args.dir) / f'node{i}')}")
    elif args.flower_command == "connection":
        path = write_connection(Path(args.flwr_home), args.name, args.address, args.ca,
                                insecure_plaintext=args.insecure_plaintext)
        print(f"wrote {path}")
    return 0


def register(subparsers) -> None:
    """`ltfed flower {app,certs,keys,connection}`."""
    p = subparsers.add_parser("flower", help="files for SFL on Flower: the app folder, TLS certificates, node keys",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="flower_command", required=True)
    app = sub.add_parser("app", help="write the Flower app folder for `flwr run`")
    app.add_argument("dir")
    app.add_argument("--config", help="a run config (JSON or TOML) as for ltfed train")
    app.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (repeatable)")
    app.add_argument("--silos", type=int, required=True, help="SuperNodes (vehicles) to wait for")
    app.add_argument("--results", required=True, help="the server's output folder (metrics, final checkpoint)")
    app.add_argument("--test-data", help="KIND:PATH of the server's held-out set")
    app.add_argument("--val-data", help="KIND:PATH of the server's validation set: under "
                                        "federation.monitor.model_selection = best_val the best round's model is kept")
    app.add_argument("--wait", type=float, default=300.0, help="seconds to wait for nodes and each round")
    app.add_argument("--poll", type=float, default=GRID_POLL_S,
                     help=f"seconds between the server's pulls of the replies (default {GRID_POLL_S}; "
                          "0: Flower's send_and_receive, which pauses 3 s)")
    app.add_argument("--node-keys", metavar="DIR",
                     help="the vehicles' public keys, DIR/node<i>.pub for silo i (`ltfed flower keys`): the server "
                          "admits only these SuperNodes")
    app.add_argument("--drop-silent", action="store_true",
                     help="a vehicle that fails or does not answer a round within --wait is dropped from that round "
                          "(the others are averaged) instead of ending the run")
    app.add_argument("--insecure-no-node-auth", action="store_true",
                     help="admit ANY SuperNode that reaches the SuperLink as a vehicle (no authentication)")
    certs = sub.add_parser("certs", help="a CA and a SuperLink certificate (openssl)")
    certs.add_argument("dir")
    certs.add_argument("--name", action="append", default=["localhost"], help="DNS name of the SuperLink")
    certs.add_argument("--ip", action="append", default=["127.0.0.1"], help="IP address of the SuperLink")
    keys = sub.add_parser("keys", help="SuperNode key pairs (ssh-keygen, ECDSA P-384)")
    keys.add_argument("dir")
    keys.add_argument("n", type=int)
    conn = sub.add_parser("connection", help="the flwr CLI's connection file ($FLWR_HOME/config.toml)")
    conn.add_argument("flwr_home")
    conn.add_argument("name")
    conn.add_argument("address", help="HOST:PORT of the SuperLink")
    conn.add_argument("--ca", help="the CA certificate the SuperLink's TLS certificate is checked against")
    conn.add_argument("--insecure-plaintext", action="store_true",
                      help="no TLS: unencrypted and the SuperLink unauthenticated (loopback tests only)")
    p.set_defaults(func=cmd_flower)
