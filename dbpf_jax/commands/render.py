"""dbpf render --out FILE.png: a picture of a scenario from one of the cell's cameras (C MuJoCo renderer)."""

HELP = "render a scenario to a PNG from a camera of the cell (env, wrist, overview)"


def add_arguments(p):
    from dbpf_jax.scene import add_scenario_arguments

    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--camera", default="overview", choices=("env", "wrist", "overview"))
    p.add_argument("--width", type=int, default=None, help="pixels (default: the camera's resolution; overview 960)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--bin-x", type=float, default=None, help="world x of the bin (default: its start pose)")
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
    img = scene.render(m, d, args.camera, w, h)
    Image.fromarray(img).save(args.out)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]}, camera {args.camera}, {sc.scenario})")
    return 0
