"""TAMN for the simulated cell of dbpf_jax/scene.py (conveyor along world x at y = -0.5 beside the robot): the
same data and training jobs on the cell's picking region, at a CPU-sized data set.

    nice -n 10 python train/cell_job.py --n-poses 30000 --out out/tamn_cell --export dbpf_jax/data --name tamn_cell
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-poses", type=int, default=100_000, help="DataConfig.n_poses")
    ap.add_argument("--out", type=Path, default=Path("out/tamn_cell"))
    ap.add_argument("--export", type=Path, default=None, help="folder for the exported weights")
    ap.add_argument("--name", default="tamn_cell", help="file stem of the exported weights")
    args = ap.parse_args(argv)

    from dbpf_jax import tamn
    from dbpf_jax.robot import load_panda

    ws = tamn.CELL_WORKSPACE
    dcfg = dataclasses.replace(tamn.DataConfig(), n_poses=args.n_poses, workspace=ws)
    print(json.dumps(tamn.generate_dataset(load_panda(), dcfg, args.out / "data")))
    s = tamn.train(tamn.TrainConfig(), args.out / "data", args.out / "fit", ws)
    print(json.dumps(s, indent=1))
    if args.export is not None:
        print("exported:", tamn.export(args.out / "fit", args.export, extra={"data": tamn._as_dict(dcfg)},
                                       name=args.name))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
