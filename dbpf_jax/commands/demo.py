"""dbpf demo --out FILE.gif: one full DBPF episode (default) or a batch of the scripted test picker, as a video.

The DBPF video shows the environment camera with the target suction pose s_tar drawn (and the task mode), beside
the wrist depth image the controller perceived.
"""

HELP = "run a full DBPF episode (or the scripted picker) and write a GIF/MP4 and a PNG of its last frame"


def add_arguments(p):
    from dbpf_jax.scene import add_scenario_arguments

    p.add_argument("--out", default="demo.gif", help="GIF (or MP4) to write; a PNG of the last frame goes beside it")
    p.add_argument("--batch", type=int, default=4, help="episodes stepped together (default %(default)s)")
    p.add_argument("--ticks", type=int, default=1000,
                   help="50 Hz control ticks at most (default %(default)s: the sweeps' 20 s episode; "
                        "it ends at the pick)")
    p.add_argument("--backend", default="cpu", choices=("cpu", "mjx"))
    p.add_argument("--camera", default="env", choices=("env", "wrist", "overview"))
    p.add_argument("--every", type=int, default=3, help="keep every n-th tick as a frame (default %(default)s)")
    p.add_argument("--controller", default="dbpf", choices=("dbpf", "scripted"),
                   help="the full DBPF controller (one episode, C MuJoCo) or the scripted test picker")
    p.add_argument("--method", default="dbpf", help="DBPF variant: dbpf, dbpf-no-vm, dbpf-no-rs, dbpf-no-do, "
                                                     "dbpf-no-tam (default %(default)s)")
    p.add_argument("--quality", default="fast", choices=("fast", "full"), help="controller preset (default fast)")
    add_scenario_arguments(p)
    p.set_defaults(motion="constant", objects=5, speed="0.06")


def _dbpf(args) -> int:
    import time
    from pathlib import Path

    import cv2
    import imageio.v2 as imageio
    import mujoco
    import numpy as np

    from dbpf_jax import loop, scene, task
    from dbpf_jax.experiments import Cell

    sc = scene.scenario_from_args(args)
    cell = Cell(bin=sc.bin, objects=sc.n_objects, arrangement=sc.arrangement, motion=sc.motion, speed=sc.speed)
    lc = loop.LoopConfig.quality(args.quality)
    lc = type(lc)(**{**lc.__dict__, "max_time": args.ticks * 0.02})
    ep = loop.Episodes(cell, "cpu", lc)
    m = ep.sc.model
    W, H = 480, 270
    renderer = mujoco.Renderer(m, height=H, width=W)
    cam = m.camera(args.camera).id
    frames, last_depth = [], [None]
    names = {int(v): v.name for v in task.Mode}

    def project(d, p_world):
        R = d.cam_xmat[cam].reshape(3, 3)
        pc = R.T @ (p_world - d.cam_xpos[cam])  # MuJoCo camera: looks along -z, y up
        if pc[2] >= -1e-3:
            return None
        f = 0.5 * H / np.tan(np.radians(m.cam_fovy[cam]) / 2)
        return int(W / 2 + f * pc[0] / -pc[2]), int(H / 2 - f * pc[1] / -pc[2])

    def grab(k, state, cmd, depth):
        if k % args.every == 0 or depth.any():
            last_depth[0] = depth[0] if depth.any() else last_depth[0]
        if k % args.every:
            return
        d = state.datas[0]
        renderer.update_scene(d, camera=args.camera)
        img = np.ascontiguousarray(renderer.render())
        T = np.asarray(cmd.T_target[0])
        uv = project(d, T[:3, 3])
        if uv is not None:
            tip = project(d, T[:3, 3] - 0.06 * T[:3, 2])
            cv2.circle(img, uv, 5, (255, 220, 0), 2)
            if tip is not None:
                cv2.line(img, uv, tip, (255, 220, 0), 2)
        mode = names.get(int(cmd.mode[0]), "?")
        cv2.putText(img, f"t {k * 0.02:4.1f} s  {mode}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        dep = last_depth[0] if last_depth[0] is not None else np.zeros((36, 64), np.float32)
        dv = (255 * np.clip(1.0 - dep / 0.8, 0, 1) * (dep > 0)).astype(np.uint8)
        dv = cv2.resize(cv2.applyColorMap(dv, cv2.COLORMAP_VIRIDIS)[..., ::-1], (int(H * dep.shape[1] / dep.shape[0]), H),
                        interpolation=cv2.INTER_NEAREST)
        cv2.putText(dv, "wrist depth", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        frames.append(np.concatenate([img, dv], axis=1))

    t0 = time.time()
    res, _ = loop.run_cpu(ep, args.method, [args.seed], on_tick=grab)
    wall = time.time() - t0
    out = Path(args.out)
    imageio.mimsave(out, frames, **({"duration": 1000 * args.every * 0.02, "loop": 0} if out.suffix == ".gif"
                                    else {"fps": 50 / args.every}))
    imageio.imwrite(out.with_suffix(".png"), frames[-1])
    r = res[0]
    print(f"DBPF ({args.method}) on {sc.motion} {sc.speed} m/s, {sc.n_objects} objects, {sc.bin} bin: "
          f"success {r.success}, total time {r.total_time}, collision {r.collision}, failure {r.failure or '-'} "
          f"({wall:.0f} s wall, rendering included)")
    print(f"wrote {out} ({len(frames)} frames) and {out.with_suffix('.png')}")
    return 0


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

    if args.controller == "dbpf":
        return _dbpf(args)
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
              f"lift at {float(m_.t_lift[i]):.2f} s, collision {bool(m_.collision[i])}, "
              f"unstable {bool(m_.unstable[i])}")
    print(f"wrote {out} ({len(frames)} frames) and {out.with_suffix('.png')}")
    return 0
