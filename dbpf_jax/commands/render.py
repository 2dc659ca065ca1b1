"""dbpf render --out FILE.png: a picture of a scenario from one of the cell's cameras (C MuJoCo renderer)."""

HELP = "render a scenario to a PNG from a camera of the cell (env, wrist, overview)"


def add_arguments(p):
    from dbpf_jax.scene import add_scenario_arguments

    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--camera", default="overview", choices=("env", "wrist", "overview"))
    p.add_argument("--width", type=int, default=None, help="pixels (default: the camera's resolution; overview 960)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--bin-x", type=float, default=None, help="world x of the bin (default: its start pose)")
    p.add_argument("--depth", action="store_true",
                   help="with --camera wrist: the simulated D435 depth image (ray cast, noise-free) instead of RGB")
    add_scenario_arguments(p)


def main(args) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    from PIL import Image

    from dbpf_jax import scene

    sc = scene.build_scene(scene.scenario_from_args(args, n_layouts=1))
    m = sc.model
    d = mujoco.MjData(m)
    d.qpos[:] = sc.layouts[0]
    if args.bin_x is not None:
        shift = args.bin_x - scene.BIN_START_X
        d.qpos[sc.ids["bin_qpos"][0]] += shift
        for a in sc.ids["obj_qpos"]:
            d.qpos[a] += shift
    mujoco.mj_forward(m, d)
    w, h = args.width, args.height
    if w is None and args.camera == "overview":
        w, h = 960, 720
    elif w is not None and h is None:
        raise SystemExit("--height is needed with --width")
    if args.depth:
        if args.camera != "wrist":
            raise SystemExit(f"--depth: allowed only with --camera wrist; got --camera {args.camera}")
        import numpy as np

        from dbpf_jax import sensors
        from dbpf_jax.perception import d435_depth

        cid = m.camera("wrist").id
        T = sensors.camera_pose_from_data(d.cam_xpos[cid], d.cam_xmat[cid])
        intr = d435_depth(w or 128, h or 75)
        dep = sensors.depth_image_mujoco(m, d, T, intr, bodyexclude=m.body("flange").id)
        g = (255 * np.clip(1.0 - dep / max(float(dep.max()), 1e-3), 0, 1) * (dep > 0)).astype(np.uint8)
        img = np.repeat(np.kron(g, np.ones((4, 4), np.uint8))[..., None], 3, axis=2)
        print(f"depth: {int((dep > 0).sum())} of {dep.size} pixels valid, {dep[dep > 0].min() if (dep > 0).any() else 0:.3f}"
              f" .. {dep.max():.3f} m (near = bright, no return = black, shown 4x)")
    else:
        img = scene.render(m, d, args.camera, w, h)
    Image.fromarray(img).save(args.out)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]}, camera {args.camera}, {sc.scenario})")
    return 0
