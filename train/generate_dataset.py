"""TAMN data job: N tool poses in the picking workspace x 128 exact TAM scores (Eq. 1-3), in resumable chunks.

    nice -n 10 python train/generate_dataset.py --out out/tamn_data            # 100,000 poses (the paper's size)
    python train/generate_dataset.py --out out/tamn_small --n-poses 4000        # a quick one

Chunks already in --out are kept: re-running the same command resumes an interrupted job.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("out/tamn_data"), help="folder of the chunks")
    ap.add_argument("--n-poses", type=int, default=None, help="data set size (DataConfig.n_poses, 100000)")
    ap.add_argument("--chunk-size", type=int, default=None, help="poses per chunk (DataConfig.chunk_size)")
    args = ap.parse_args(argv)

    import dataclasses

    from dbpf_jax.robot import load_panda
    from dbpf_jax.tamn import DataConfig, generate_dataset

    cfg = DataConfig()
    over = {k: v for k, v in (("n_poses", args.n_poses), ("chunk_size", args.chunk_size)) if v is not None}
    cfg = dataclasses.replace(cfg, **over)
    summary = generate_dataset(load_panda(), cfg, args.out)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
