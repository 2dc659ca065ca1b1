"""dbpf demo --out FILE.gif: a short batched episode of the scripted test picker, seen by the environment camera."""

HELP = "run a short batched scripted pick episode and write a GIF (and a PNG of its last frame)"


def add_arguments(p):
    from dbpf_jax.scene import add_scenario_arguments

    p.add_argument("--out", default="demo.gif", help="GIF (or MP4) to write; a PNG of the last frame goes beside it")
    p.add_argument("--batch", type=int, default=4, help="episodes stepped together (default %(default)s)")
    p.add_argument("--ticks", type=int, default=250, help="50 Hz control ticks (default %(default)s)")
    p.add_argument("--backend", default="cpu", choices=("cpu", "mjx"))
    p.add_argument("--camera", default="env", choices=("env", "wrist", "overview"))
    p.add_argument("--every", type=int, default=3, help="keep every n-th tick as a frame (default %(default)s)")
    add_scenario_arguments(p)
    p.set_defaults(motion="static", objects=3)


def main(args) -> int:
    import os
    import time
    from pathlib import Path

    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v2 as imageio
    import jax
    import mujoco
    import numpy as np

    from dbpf_jax import scene, sim

    if not 1 <= args.batch <= 4096:
        raise SystemExit(f"--batch must be in [1, 4096], got {args.batch}")
    scenario = scene.scenario_from_args(args)
    env = sim.make_env(scenario, args.backend)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.batch)
    size = (480, 360) if args.camera == "overview" else (None, None)
    m = env.scene.model
    res = m.cam_resolution[m.camera(args.camera).id]
    renderer = mujoco.Renderer(m, height=size[1] or int(res[1]), width=size[0] or int(res[0]))
    frames = []

    def grab(t, state):
        if t % args.every == 0:
            frames.append(sim.render_state(env, state, 0, args.camera, renderer, *size))

    t0 = time.time()
    state = sim.scripted_pick(env, keys, n_ticks=args.ticks, on_tick=grab)
    wall = time.time() - t0
    m_ = jax.tree_util.tree_map(np.asarray, env.metrics(state))
    out = Path(args.out)
    imageio.mimsave(out, frames, **({"duration": 1000 * args.every * 0.02, "loop": 0} if out.suffix == ".gif"
                                    else {"fps": 50 / args.every}))
    imageio.imwrite(out.with_suffix(".png"), frames[-1])
    print(f"{args.batch} episodes of {scenario.motion} / {scenario.n_objects} objects on {args.backend}: "
          f"{args.ticks} ticks in {wall:.1f} s (rendering included)")
    for i in range(args.batch):
        print(f"  episode {i}: success {bool(m_.success[i])}, picked {int(m_.picked[i])}, "
              f"lift at {float(m_.t_lift[i]):.2f} s, collision {bool(m_.collision[i])}, unstable {bool(m_.unstable[i])}")
    print(f"wrote {out} ({len(frames)} frames) and {out.with_suffix('.png')}")
    return 0
