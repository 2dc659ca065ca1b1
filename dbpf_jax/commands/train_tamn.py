"""``dbpf train-tamn``: make the TAMN data set (exact TAM, Eq. 1-3) and train the network on it.

Both stages resume: chunks already written and epochs already checkpointed under --out are not redone.
``--small`` is a preset that finishes in about a minute on a CPU (768 poses, a small network, 20 epochs).
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "generate the TAMN data set and train TAMN (resumable; --small for a one-minute CPU run)"


def presets(small: bool):
    """(DataConfig, TrainConfig) of the full job (the paper's 100,000 poses, 200 epochs) or of --small."""
    from dbpf_jax.tamn import DataConfig, TrainConfig

    if small:
        return (DataConfig(n_poses=768, chunk_size=256),
                TrainConfig(epochs=20, batch_size=64, lr=1e-3, width=64, depth=2))
    return DataConfig(), TrainConfig()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--small", action="store_true", help="one-minute CPU preset (768 poses, 20 epochs, lr 1e-3)")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder: data/ chunks, fit/ checkpoint, loss.png (default out/tamn or out/tamn_small)")
    p.add_argument("--stage", choices=("all", "data", "fit"), default="all", help="which stage(s) to run")
    p.add_argument("--export", type=Path, default=None,
                   help="after training, write tamn.msgpack + tamn.json to this folder (e.g. dbpf_jax/data)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args) -> int:
    import json

    from dbpf_jax import tamn
    from dbpf_jax.robot import load_panda

    data_cfg, train_cfg = presets(args.small)
    out = args.out or Path("out/tamn_small" if args.small else "out/tamn")
    if args.stage in ("all", "data"):
        s = tamn.generate_dataset(load_panda(), data_cfg, out / "data", progress=not args.quiet)
        print("data:", json.dumps(s))
    if args.stage in ("all", "fit"):
        s = tamn.train(train_cfg, out / "data", out / "fit", data_cfg.workspace, progress=not args.quiet)
        print("fit:", json.dumps(s))
        print(f"loss curve: {out / 'fit' / 'loss.png'}")
        if args.export is not None:
            print("exported:", tamn.export(out / "fit", args.export))
    return 0
