"""``dbpf cloud``: the wrist camera's point cloud of a cell with its suction candidates coloured by score."""

from __future__ import annotations

import argparse

HELP = "picture of the wrist depth image, the cropped point cloud and its suction candidates (score U = seal x wrench)"

# an arm pose that looks down into a bin at the picking region's centre (x = 0, y = -0.5)
Q_LOOK = (-1.57, -0.2, 0.0, -2.3, 0.0, 2.1, 0.785)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output PNG (a second one, <out>_depth.png, holds the depth image)")
    p.add_argument("--bin", default="middle", help="small | middle | large (default: middle)")
    p.add_argument("--n-objects", type=int, default=5, help="objects in the bin (default: 5)")
    p.add_argument("--arrangement", default="neat", help="neat | cluttered (default: neat)")
    p.add_argument("--seed", type=int, default=0, help="object set, layout and noise seed (default: 0)")
    p.add_argument("--width", type=int, default=128, help="depth image width in px (default: 128)")
    p.add_argument("--height", type=int, default=75, help="depth image height in px (default: 75)")
    p.add_argument("--bin-x", type=float, default=0.0, help="bin position along the conveyor (m, default: 0)")
    p.add_argument("--clean", action="store_true", help="no depth noise")


def main(args) -> int:
    import os
    from pathlib import Path

    os.environ.setdefault("MUJOCO_GL", "egl")
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco
    import numpy as np

    from dbpf_jax import perception, robot, scene, sensors

    sc = scene.Scenario(bin=args.bin, n_objects=args.n_objects, arrangement=args.arrangement, seed=args.seed,
                        n_layouts=1, motion="static", speed=0.0)
    cell = scene.build_scene(sc)
    m, ids = cell.model, cell.ids
    d = mujoco.MjData(m)
    d.qpos[:] = cell.layouts[0]
    d.qpos[ids["arm_qpos"]] = Q_LOOK
    d.qpos[ids["bin_qpos"]] = [args.bin_x - scene.BIN_START_X, 0.0]
    for a in ids["obj_qpos"]:  # objects ride with the bin
        d.qpos[a] += args.bin_x - scene.BIN_START_X
    mujoco.mj_forward(m, d)

    intr = perception.d435_depth(args.width, args.height)
    panda = robot.load_panda(sc.tool)
    T_cam = np.asarray(robot.camera_pose(panda, jnp.asarray(Q_LOOK, jnp.float32)), np.float64)
    depth = sensors.depth_image_mujoco(m, d, T_cam, intr, bodyexclude=m.body("flange").id)
    key = jax.random.key(args.seed)
    if not args.clean:
        depth = np.asarray(sensors.add_depth_noise(jnp.asarray(depth), jax.random.fold_in(key, 1), intr))
    T_bin = np.eye(4)
    T_bin[:3, :3] = d.xmat[ids["bin_body"]].reshape(3, 3)
    T_bin[:3, 3] = d.xpos[ids["bin_body"]]
    lo, hi = perception.bin_box(sc.bin_size)
    out = jax.jit(lambda dep, T_c, T_b, k: perception.perceive(dep, T_c, T_b, lo, hi, k, intr))(
        jnp.asarray(depth), jnp.asarray(T_cam, jnp.float32), jnp.asarray(T_bin, jnp.float32), key)

    pts, ok = np.asarray(out.points), np.asarray(out.valid)
    c = out.candidates
    v = np.asarray(c.valid)
    cp, cn, cs = np.asarray(c.position)[v], np.asarray(c.normal)[v], np.asarray(c.score)[v]
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)

    fig = plt.figure(figsize=(12, 5))
    ax0 = fig.add_subplot(1, 2, 1)
    im = ax0.imshow(np.where(depth > 0, depth, np.nan), cmap="viridis")
    ax0.set_title(f"wrist depth {intr.width}x{intr.height} (m); {int((depth == 0).sum())} px without return")
    fig.colorbar(im, ax=ax0, fraction=0.03)
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    ax.scatter(*pts[ok].T, s=2, c="0.6", depthshade=False)
    sc_plot = ax.scatter(*cp.T, s=30, c=cs, cmap="plasma", vmin=0, vmax=1, depthshade=False)
    for p, n in zip(cp, cn):
        ax.plot(*np.stack([p, p + 0.02 * n]).T, c="k", lw=0.8)
    ax.set_title(f"cropped cloud: {int(out.n_points)} points; {int(v.sum())} candidates after NMS")
    fig.colorbar(sc_plot, ax=ax, fraction=0.03, label="U = seal x wrench")
    if len(pts[ok]):
        mid, span = pts[ok].mean(0), np.ptp(pts[ok], 0).max() / 2 + 0.01
        ax.set_xlim(mid[0] - span, mid[0] + span)
        ax.set_ylim(mid[1] - span, mid[1] + span)
        ax.set_zlim(mid[2] - span, mid[2] + span)
    ax.view_init(elev=60, azim=-60)
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)

    depth_path = out_path.with_name(out_path.stem + "_depth.png")
    plt.imsave(depth_path, np.where(depth > 0, depth, np.nan), cmap="viridis")
    print(f"wrote {out_path} and {depth_path}: {int(out.n_points)} points in the bin, {int(v.sum())} candidates, "
          f"best U = {cs.max() if len(cs) else float('nan'):.3f}")
    return 0
