"""TAMN training job: MSE, Adam lr 1e-4, 200 epochs (the paper's recipe) on a data set made by generate_dataset.py.

    nice -n 10 python train/train_tamn.py --data out/tamn_data --run out/tamn_fit --export dbpf_jax/data

Checkpoints every TrainConfig.ckpt_every epochs to --run/checkpoint.msgpack; re-running the same command resumes
from the last checkpoint. Writes --run/loss.png and --run/summary.json; --export writes the shipped weights.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("out/tamn_data"), help="folder of the data chunks")
    ap.add_argument("--run", type=Path, default=Path("out/tamn_fit"), help="checkpoint / results folder")
    ap.add_argument("--export", type=Path, default=None, help="write tamn.msgpack + tamn.json here when done")
    ap.add_argument("--stop-after", type=int, default=None, help="train at most this many epochs in this call")
    args = ap.parse_args(argv)

    from dbpf_jax import tamn

    data = json.loads((args.data / "manifest.json").read_text())["data"]
    ws = tamn.Workspace(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["workspace"].items()})
    summary = tamn.train(tamn.TrainConfig(), args.data, args.run, ws, stop_after=args.stop_after)
    print(json.dumps(summary, indent=1))
    if args.export is not None:
        print("exported:", tamn.export(args.run, args.export, extra={"data": data}))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
