"""TAMN at the paper's scale on a GPU: 100,000 poses x 128 exact TAM scores, then 200 epochs, then export.

    python benchmarks/gpu_tamn.py --out $OUT/tamn --work /tmp/tamn

The workspace is the picking region of the cell in dbpf_jax/scene.py (robot base frame = world frame there):
the conveyor runs along world x at y = -0.5, so poses cover x in [-0.5, 0.5], y in [-0.85, -0.15], z in
[0, 0.6]. Timings of each stage go to timing.json next to the exported weights.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--work", type=Path, default=Path("/tmp/tamn"))
    ap.add_argument("--n-poses", type=int, default=100_000)
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args(argv)

    import dataclasses

    import jax

    from dbpf_jax import tamn
    from dbpf_jax.robot import load_panda

    ws = tamn.Workspace(x=(-0.5, 0.5), y=(-0.85, -0.15), z=(0.0, 0.6))
    timing = {"device": str(jax.devices()[0].device_kind), "n_poses": args.n_poses}
    t0 = time.perf_counter()
    dcfg = dataclasses.replace(tamn.DataConfig(), n_poses=args.n_poses, workspace=ws)
    timing["data"] = tamn.generate_dataset(load_panda(), dcfg, args.work / "data", progress=False)
    timing["data_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    tcfg = dataclasses.replace(tamn.TrainConfig(), epochs=args.epochs, batch_size=args.batch)
    timing["fit"] = tamn.train(tcfg, args.work / "data", args.work / "fit", ws=ws, progress=False)
    timing["fit_s"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    tamn.export(args.work / "fit", args.out, extra={"device": timing["device"]})
    (args.out / "loss.png").write_bytes((args.work / "fit" / "loss.png").read_bytes())
    (args.out / "timing.json").write_text(json.dumps(timing, indent=1, default=str))
    print(json.dumps(timing, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
