"""TAMN: the Tendency-Aware Manipulability Network (Section III-A), its data set and its training job.

The network maps a suction tool pose to the 128 TAM scores T(p, n_k) of ``dbpf_jax.tam`` (one per Fibonacci
direction n_k). Pose encoding (``encode``): the tool position scaled to [-1, 1] over the workspace box and the
approach (tool z) axis, plus two functions of these that the reachability boundary follows (the flange point and
its distance from the shoulder). The rotation about the approach axis is left out because exact TAM does not depend on
it (see dbpf_jax/tam.py). Poses outside the training workspace are scored -1 (unreachable) by the scorer,
since the network knows nothing there.

Data: ``generate_dataset`` writes chunks ``chunk_NNNNN.npz`` (atomic renames) and skips chunks already on disk,
so an interrupted run resumes. Training: ``train`` runs MSE + Adam, checkpoints with flax.serialization and
resumes from the last saved epoch, and ``export`` writes the weights shipped in dbpf_jax/data/.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import tam
from dbpf_jax.paths import data_dir
from dbpf_jax.robot import Panda



@dataclasses.dataclass(frozen=True)
class Workspace:
    """Where TAMN is trained and valid: tool positions in a box in the robot base frame (m) above the conveyor,
    approach axes within ``max_tilt_deg`` of straight down, rotation about the approach axis free."""

    x: tuple[float, float] = (0.3, 0.8)
    y: tuple[float, float] = (-0.4, 0.4)
    z: tuple[float, float] = (0.0, 0.6)
    max_tilt_deg: float = 60.0

    def __post_init__(self):
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"Workspace.{name} must be (low, high) with low < high, got {(lo, hi)}")
        if not 0.0 < self.max_tilt_deg <= 180.0:
            raise ValueError(f"Workspace.max_tilt_deg must be in (0, 180], got {self.max_tilt_deg}")

    def bounds(self) -> tuple[jax.Array, jax.Array]:
        return jnp.array([self.x[0], self.y[0], self.z[0]]), jnp.array([self.x[1], self.y[1], self.z[1]])


# The picking region of the simulated cell (dbpf_jax/scene.py: base = world, conveyor along x at y = -0.5).
CELL_WORKSPACE = Workspace(x=(-0.5, 0.5), y=(-0.85, -0.15), z=(0.0, 0.6))


def sample_poses(key: jax.Array, n: int, ws: Workspace = Workspace()) -> jax.Array:
    """n tool poses (n, 4, 4): positions uniform in the box, approach axes uniform on the spherical cap around
    -z (uniform cos tilt), rotation about the approach axis uniform."""
    k_pos, k_cos, k_az, k_yaw = jax.random.split(key, 4)
    lo, hi = ws.bounds()
    p = jax.random.uniform(k_pos, (n, 3), minval=lo, maxval=hi)
    cos_t = jax.random.uniform(k_cos, (n,), minval=math.cos(math.radians(ws.max_tilt_deg)), maxval=1.0)
    az = jax.random.uniform(k_az, (n,), minval=0.0, maxval=2 * math.pi)
    sin_t = jnp.sqrt(1.0 - cos_t ** 2)
    z = jnp.stack([sin_t * jnp.cos(az), sin_t * jnp.sin(az), -cos_t], axis=1)  # (n, 3) approach axis
    ref = jnp.where(jnp.abs(z[:, :1]) < 0.9, jnp.array([[1.0, 0.0, 0.0]]), jnp.array([[0.0, 1.0, 0.0]]))
    x0 = ref - jnp.sum(ref * z, 1, keepdims=True) * z
    x0 = x0 / jnp.linalg.norm(x0, axis=1, keepdims=True)
    y0 = jnp.cross(z, x0)
    yaw = jax.random.uniform(k_yaw, (n, 1), minval=0.0, maxval=2 * math.pi)
    x = jnp.cos(yaw) * x0 + jnp.sin(yaw) * y0
    y = jnp.cross(z, x)
    T = jnp.zeros((n, 4, 4)).at[:, 3, 3].set(1.0)
    return T.at[:, :3, 0].set(x).at[:, :3, 1].set(y).at[:, :3, 2].set(z).at[:, :3, 3].set(p)


# Derived inputs that make reachability easy to learn: the flange point (tool point moved back along the approach
# axis by flange + tool length, 0.107 + 0.12 m) and its distance from the shoulder (joint 2, 0.333 m above link0).
FLANGE_BACK = 0.227
SHOULDER = (0.0, 0.0, 0.333)
REACH_MID, REACH_HALF = 0.7, 0.3  # the shoulder distance's scaling: 0.4-1.0 m -> -1..1
WORKSPACE_MARGIN = 1e-3  # in_workspace's tolerance (m, and on the tilt's cosine)
N_INPUTS = 10


def encode(T_base_tool: jax.Array, ws: Workspace = Workspace()) -> jax.Array:
    """Network input (..., 10): position scaled to [-1, 1] over the box, the approach axis, the flange point
    (same scaling) and its distance from the shoulder (scaled so that 0.4-1.0 m maps to -1..1)."""
    lo, hi = ws.bounds()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    p, z = T_base_tool[..., :3, 3], T_base_tool[..., :3, 2]
    w = p - FLANGE_BACK * z
    r = jnp.linalg.norm(w - jnp.asarray(SHOULDER), axis=-1, keepdims=True)
    return jnp.concatenate([(p - mid) / half, z, (w - mid) / half, (r - REACH_MID) / REACH_HALF], axis=-1)


def in_workspace(T_base_tool: jax.Array, ws: Workspace = Workspace(), margin: float = WORKSPACE_MARGIN) -> jax.Array:
    """(...,) bool: pose inside the box (plus margin) with an approach axis inside the cone."""
    return _inside(T_base_tool[..., :3, 3], T_base_tool[..., :3, 2], ws, margin)


def _inside(p: jax.Array, z: jax.Array, ws: Workspace, margin: float = WORKSPACE_MARGIN) -> jax.Array:
    """in_workspace of a base-frame position p (..., 3) and approach axis z (..., 3)."""
    lo, hi = ws.bounds()
    in_box = jnp.all((p >= lo - margin) & (p <= hi + margin), axis=-1)
    return in_box & (-z[..., 2] >= math.cos(math.radians(ws.max_tilt_deg)) - margin)


class TAMN(nn.Module):
    """MLP: pose encoding (..., 10) -> TAM scores (..., 128)."""

    width: int = 256
    depth: int = 3
    n_out: int = tam.N_DIRECTIONS

    @nn.compact
    def __call__(self, x):
        for _ in range(self.depth):
            x = nn.gelu(nn.Dense(self.width)(x))
        return nn.Dense(self.n_out)(x)


# ----------------------------------------------------------------------------------------- data set


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The TAMN data set: ``n_poses`` poses x 128 exact TAM scores (Eq. 1-3), in chunks."""

    n_poses: int = 100_000
    chunk_size: int = 2_000
    seed: int = 0
    workspace: Workspace = Workspace()
    tam: tam.TamConfig = tam.TamConfig()

    def __post_init__(self):
        if self.n_poses < 1 or self.chunk_size < 1:
            raise ValueError(f"DataConfig.n_poses and chunk_size must be >= 1, got {self.n_poses}, {self.chunk_size}")

    @property
    def n_chunks(self) -> int:
        return -(-self.n_poses // self.chunk_size)


def _as_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def generate_dataset(panda: Panda, cfg: DataConfig, out_dir: Path, progress: bool = True) -> dict:
    """Write chunks ``chunk_NNNNN.npz`` (pose (n, 4, 4), ok (n,), scores (n, 128)) under out_dir; chunks already
    on disk are kept, so an interrupted run resumes. Chunk i always holds the same poses (key fold_in(seed, i)).

    Returns a summary: chunks written now, chunks total, seconds, poses per second of the chunks written now.
    """
    import time

    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = out_dir / "manifest.json"
    meta = {"data": _as_dict(cfg)}
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if old["data"] != meta["data"]:
            raise ValueError(f"{out_dir} holds a data set made with another DataConfig; use another folder")
    manifest.write_text(json.dumps(meta, indent=1))
    dirs = tam.directions()
    score = jax.jit(jax.vmap(lambda T: tam.tam_scores(panda, T, dirs, cfg.tam)))
    todo = [i for i in range(cfg.n_chunks) if not (out_dir / f"chunk_{i:05d}.npz").exists()]
    t0, done = time.perf_counter(), 0
    for i in tqdm(todo, desc="TAM chunks", disable=not progress, initial=cfg.n_chunks - len(todo),
                  total=cfg.n_chunks):
        n = min(cfg.chunk_size, cfg.n_poses - i * cfg.chunk_size)
        T = sample_poses(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i), cfg.chunk_size, cfg.workspace)
        scores, ok = jax.block_until_ready(score(T))  # same shape every chunk: compiled once
        tmp = out_dir / f"chunk_{i:05d}.tmp.npz"
        np.savez(tmp, pose=np.asarray(T[:n]), ok=np.asarray(ok[:n]), scores=np.asarray(scores[:n], np.float32))
        tmp.rename(out_dir / f"chunk_{i:05d}.npz")
        done += n
    dt = time.perf_counter() - t0
    return {"chunks_written": len(todo), "chunks_total": cfg.n_chunks, "seconds": dt,
            "poses_per_s": done / dt if done else float("nan")}


def load_dataset(out_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All chunks on disk, in chunk order: poses (N, 4, 4), ok (N,), scores (N, 128)."""
    files = sorted(Path(out_dir).glob("chunk_[0-9][0-9][0-9][0-9][0-9].npz"))
    if not files:
        raise FileNotFoundError(f"no chunk_NNNNN.npz in {out_dir}: run the data job first")
    parts = [np.load(f) for f in files]
    return tuple(np.concatenate([p[k] for p in parts]) for k in ("pose", "ok", "scores"))


# ----------------------------------------------------------------------------------------- training


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The paper's recipe: MSE, Adam with learning rate 1e-4, 200 epochs; a held-out validation split."""

    epochs: int = 200
    batch_size: int = 64
    lr: float = 1e-4
    val_fraction: float = 0.1
    width: int = 256
    depth: int = 3
    ckpt_every: int = 5
    seed: int = 0

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or self.ckpt_every < 1:
            raise ValueError("TrainConfig.epochs, batch_size and ckpt_every must be >= 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"TrainConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr must be > 0, got {self.lr}")


def split(n: int, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Fixed train / validation indices of an n-pose data set."""
    perm = np.random.default_rng(cfg.seed).permutation(n)
    n_val = max(1, int(round(n * cfg.val_fraction)))
    return perm[n_val:], perm[:n_val]


def _mse_chunked(apply, params, X, Y, chunk: int = 8192) -> float:
    tot = 0.0
    for i in range(0, X.shape[0], chunk):
        tot += float(jnp.sum((apply(params, X[i:i + chunk]) - Y[i:i + chunk]) ** 2))
    return tot / (X.shape[0] * Y.shape[1])


def train(cfg: TrainConfig, data_path: Path, run_dir: Path, ws: Workspace = Workspace(),
          progress: bool = True, stop_after: int | None = None) -> dict:
    """Fit TAMN on the chunks in data_path; checkpoint to run_dir/checkpoint.msgpack every ``ckpt_every`` epochs
    and resume from it; write run_dir/loss.png and run_dir/summary.json. Returns the summary.

    ``stop_after``: run at most this many epochs in this call (a time slice); a later call resumes from the
    last checkpoint."""
    import optax
    from tqdm import tqdm

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    poses, ok, scores = load_dataset(data_path)
    X = np.asarray(encode(jnp.asarray(poses), ws))
    tr, va = split(len(X), cfg)
    X_tr, Y_tr, X_va, Y_va = (jnp.asarray(a) for a in (X[tr], scores[tr], X[va], scores[va]))
    model = TAMN(cfg.width, cfg.depth)
    apply = jax.jit(lambda p, x: model.apply({"params": p}, x))
    opt = optax.adam(cfg.lr)
    params = model.init(jax.random.PRNGKey(cfg.seed), X_tr[:1])["params"]
    state = {"params": params, "opt": opt.init(params), "epoch": 0,
             "train": np.full(cfg.epochs, np.nan, np.float32), "val": np.full(cfg.epochs, np.nan, np.float32)}
    ckpt = run_dir / "checkpoint.msgpack"
    meta = {"train": _as_dict(cfg), "workspace": _as_dict(ws), "n_poses": int(len(X))}
    if ckpt.exists():
        old = json.loads((run_dir / "run.json").read_text())
        if old != meta:
            raise ValueError(f"{run_dir} holds a run with another configuration or data set; use another folder")
        state = flax.serialization.from_bytes(state, ckpt.read_bytes())
        state["train"], state["val"] = np.array(state["train"]), np.array(state["val"])  # writable copies
    (run_dir / "run.json").write_text(json.dumps(meta, indent=1))

    steps = max(1, len(tr) // cfg.batch_size)

    def loss_fn(p, x, y):
        return jnp.mean((model.apply({"params": p}, x) - y) ** 2)

    @jax.jit
    def epoch_fn(p, o, key):
        perm = jax.random.permutation(key, X_tr.shape[0])[: steps * cfg.batch_size].reshape(steps, -1)

        def step(carry, idx):
            p, o = carry
            loss, g = jax.value_and_grad(loss_fn)(p, X_tr[idx], Y_tr[idx])
            upd, o = opt.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss

        (p, o), losses = jax.lax.scan(step, (p, o), perm)
        return p, o, jnp.mean(losses)

    start = int(state["epoch"])
    end = cfg.epochs if stop_after is None else min(cfg.epochs, start + stop_after)
    bar = tqdm(range(start, end), desc="TAMN epochs", disable=not progress, initial=start, total=cfg.epochs)
    for ep in bar:
        p, o, lt = epoch_fn(state["params"], state["opt"], jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), ep))
        state["params"], state["opt"], state["epoch"] = p, o, ep + 1
        state["train"][ep], state["val"][ep] = float(lt), _mse_chunked(apply, p, X_va, Y_va)
        bar.set_postfix(train=f"{state['train'][ep]:.5f}", val=f"{state['val'][ep]:.5f}")
        if (ep + 1) % cfg.ckpt_every == 0 or ep + 1 == end:
            tmp = run_dir / "checkpoint.tmp"
            tmp.write_bytes(flax.serialization.to_bytes(state))
            tmp.rename(ckpt)
    p = state["params"]
    pred_va = np.asarray(jnp.concatenate([apply(p, X_va[i:i + 8192]) for i in range(0, len(X_va), 8192)]))
    ok_va = ok[va]
    summary = {
        "epochs": int(state["epoch"]), "n_train": int(len(tr)), "n_val": int(len(va)),
        "reachable_fraction": float(ok.mean()),
        "train_mse_last_epoch": float(state["train"][state["epoch"] - 1]),
        "train_mse": _mse_chunked(apply, p, X_tr, Y_tr), "val_mse": _mse_chunked(apply, p, X_va, Y_va),
        "val_mse_reachable": float(np.mean((pred_va[ok_va] - scores[va][ok_va]) ** 2)) if ok_va.any() else None,
        "val_reach_accuracy": float(np.mean((pred_va.mean(1) > -0.5) == ok_va)),
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    _plot(state, run_dir / "loss.png")
    return summary


def _plot(state, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = int(state["epoch"])
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.semilogy(np.arange(1, n + 1), state["train"][:n], label="train")
    ax.semilogy(np.arange(1, n + 1), state["val"][:n], label="validation")
    ax.axhline(0.004, color="k", ls="--", lw=0.8, label="goal 0.004")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- shipped weights


@dataclasses.dataclass(frozen=True)
class TamnModel:
    """Trained TAMN: weights (a pytree) plus what is needed to use them."""

    params: dict
    width: int
    depth: int
    workspace: Workspace
    meta: dict


def export(run_dir: Path, dest: Path | None = None, extra: dict | None = None, name: str = "tamn") -> Path:
    """Copy the weights of a finished run to dest/<name>.msgpack (float16) and its description to
    dest/<name>.json."""
    run_dir, dest = Path(run_dir), Path(dest or data_dir())
    run = json.loads((run_dir / "run.json").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    cfg = TrainConfig(**run["train"])
    model = TAMN(cfg.width, cfg.depth)
    template = {"params": model.init(jax.random.PRNGKey(0), jnp.zeros((1, N_INPUTS)))["params"]}
    full = flax.serialization.msgpack_restore((run_dir / "checkpoint.msgpack").read_bytes())
    params = flax.serialization.from_state_dict(template, {"params": full["params"]})["params"]
    dest.mkdir(parents=True, exist_ok=True)
    half = jax.tree.map(lambda a: np.asarray(a, np.float16), params)  # float16 on disk: half the size
    (dest / f"{name}.msgpack").write_bytes(flax.serialization.to_bytes(half))
    meta = {"width": cfg.width, "depth": cfg.depth, "workspace": run["workspace"], "n_poses": run["n_poses"],
            "train": run["train"], "summary": summary, "tam": _as_dict(tam.TamConfig()), **(extra or {})}
    (dest / f"{name}.json").write_text(json.dumps(meta, indent=1))
    return dest / f"{name}.msgpack"


def load_tamn(path: Path | None = None, name: str = "tamn") -> TamnModel:
    """A TAMN exported to folder ``path`` as <name>.msgpack + <name>.json; by default the shipped one
    (dbpf_jax/data/tamn.*, trained on ``Workspace()``). ``name="tamn_cell"``: the shipped one for the simulated
    cell's picking region (``CELL_WORKSPACE``)."""
    d = Path(path or data_dir())
    if not (d / f"{name}.msgpack").exists():
        raise FileNotFoundError(f"{d / (name + '.msgpack')} not found: run `dbpf train-tamn` or reinstall dbpf-jax")
    meta = json.loads((d / f"{name}.json").read_text())
    ws = Workspace(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["workspace"].items()})
    model = TAMN(meta["width"], meta["depth"])
    template = model.init(jax.random.PRNGKey(0), jnp.zeros((1, N_INPUTS)))["params"]
    params = flax.serialization.from_bytes(template, (d / f"{name}.msgpack").read_bytes())
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    return TamnModel(params=params, width=meta["width"], depth=meta["depth"], workspace=ws, meta=meta)


def make_tamn_scorer(model: TamnModel, T_world_base: jax.Array | None = None, fold_input: bool = True):
    """A scorer for ``dbpf_jax.select``: tool poses T_world_tool (B, 4, 4) -> TAM scores (B, 128) in [-1, 1]
    from the network; poses outside the training workspace score -1.

    ``fold_input`` (default): the base transform and ``encode``'s scaling, both linear in the pose's entries, are
    folded (in float64, once) into the first layer's weights, so the first layer is one (B, 16) x (16, width)
    matmul of the flattened poses plus the shoulder-distance term; only that distance and the workspace mask are
    computed per pose, elementwise. The plain form (``fold_input=False``: transform, ``encode``, the network as
    trained) computes the same function; XLA splits its concatenated encoding into one matmul per piece, so the
    plain form launches more kernels, which is what a one-episode call on a GPU pays for (benchmarks/tam.py: on
    an H100, 8 instructions against 14, a call 0.040-0.042 ms inside a program against 0.052-0.054). All 16
    entries, not only the two columns used: the slice of those was one more kernel there, not fused into the matmul."""
    T_bw = np.eye(4) if T_world_base is None else np.linalg.inv(np.asarray(T_world_base, np.float64))
    params, ws = model.params, model.workspace
    if not fold_input:
        net, T_base_world = TAMN(model.width, model.depth), jnp.asarray(T_bw, jnp.float32)

        def plain(T_world_tool: jax.Array) -> jax.Array:
            T = jnp.einsum("ab,...bc->...ac", T_base_world, T_world_tool)
            y = jnp.clip(net.apply({"params": params}, encode(T, ws)), -1.0, 1.0)
            return jnp.where(in_workspace(T, ws)[..., None], y, -1.0)

        return plain

    # encode(T_bw @ T)[:9] = flat(T) @ L + c: p_base = T_bw @ T[:, 3], z_base = T_bw @ T[:, 2] (T[3, 2:] = 0, 1)
    lo, hi = (np.asarray(b, np.float64) for b in ws.bounds())
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    P, Z = np.zeros((16, 3)), np.zeros((16, 3))
    for j in range(4):
        P[4 * j + 3], Z[4 * j + 2] = T_bw[:3, j], T_bw[:3, j]
    L = np.concatenate([P / half, Z, (P - FLANGE_BACK * Z) / half], axis=1)  # (16, 9)
    c = np.concatenate([-mid / half, np.zeros(3), -mid / half])
    W0, b0 = (np.asarray(params["Dense_0"][k], np.float64) for k in ("kernel", "bias"))  # (10, width), (width,)
    W16 = jnp.asarray(L @ W0[:9], jnp.float32)
    w_r = jnp.asarray(W0[9] / REACH_HALF, jnp.float32)  # the distance input (r - REACH_MID) / REACH_HALF
    b = jnp.asarray(b0 + c @ W0[:9] - REACH_MID / REACH_HALF * W0[9], jnp.float32)
    R, t = jnp.asarray(T_bw[:3, :3], jnp.float32), jnp.asarray(T_bw[:3, 3], jnp.float32)
    shoulder = jnp.asarray(SHOULDER, jnp.float32)
    rest = [params[f"Dense_{i}"] for i in range(1, model.depth + 1)]

    def scorer(T_world_tool: jax.Array) -> jax.Array:
        def column(k):  # R @ T_world_tool[:3, k] as a sum of products (a 3 x 3 product is not worth a kernel)
            return sum(R[:, j] * T_world_tool[..., j, k, None] for j in range(3))

        p, z = column(3) + t, column(2)  # the base-frame position and approach axis
        d = p - FLANGE_BACK * z - shoulder
        r = jnp.sqrt(d[..., 0:1] ** 2 + d[..., 1:2] ** 2 + d[..., 2:3] ** 2)
        ok = _inside(p, z, ws)
        x = nn.gelu(T_world_tool.reshape(*T_world_tool.shape[:-2], 16) @ W16 + r * w_r + b)
        for layer in rest[:-1]:
            x = nn.gelu(x @ layer["kernel"] + layer["bias"])
        y = jnp.clip(x @ rest[-1]["kernel"] + rest[-1]["bias"], -1.0, 1.0)
        return jnp.where(ok[..., None], y, -1.0)

    return scorer
