"""The identifiability probe (``mvdepth-probe``): a synthetic task that only an encoding carrying
the relative camera through the value-output stream can solve.

Task (one scene; ``docs/probe.md`` has the numbers):

- ``S`` views with world-to-camera matrices ``V_s = [R_s | t_s]`` (OpenCV axes, ``t_s = -R_s c_s``
  for the centre ``c_s``) and one fixed pinhole ``K`` in pixels of a ``24 x 32`` image. Motion
  families: ``rotation`` (one shared centre, rotations differ), ``translation`` (one shared
  rotation, centres differ), ``joint`` (both differ). Rotations are a random base orientation
  times a per-view rotation of up to ``rotation_deg`` about a random axis; centres are
  ``N(0, centre_std^2 I)``. With ``world="first"`` (the default, the project's scene
  normalisation: frame 0 is the identity) the world is then moved onto view 0's frame; with
  ``world="random"`` it stays a random rigid frame.
- Each view has ``1 + h * w`` tokens: one query token (the PE's special token) and a grid of
  patch tokens. Every patch token holds a random content code and a random 3D point given in its
  own view's camera frame (uniform in ``[-1, 1]^2 x [1, 3]``, independent of the cameras).
- The query token of view ``i`` holds the code of one patch token ``p`` of another view ``j``
  (the content key). Its target is that token's point expressed in view ``i``'s camera frame:
  ``x_i = R_i R_j^T (x_j - t_j) + t_i`` (:func:`transfer_points`, i.e. ``V_i V_j^-1 [x_j; 1]``).
- Routing (``routing="source"``, the protocol's amendment 1): every token attends to exactly one
  key, a query token to its source token, a patch token to itself. A softmax over one key is 1,
  so the attention weights cannot depend on the cameras and the query-key stream cannot help:
  camera information reaches the query only through the value-output stream. With
  ``routing="free"`` (the task as first registered) every token attends to all, and a camera in
  qk alone gets far below chance through camera-dependent attention weights.
- Target ``point`` (default): view j's point seen from view i, above. Target ``camera``: the
  relative camera ``V_i V_j^-1`` itself (its top ``3 x 4`` block).
- The error is the root mean squared distance ``sqrt(mean ||pred - target||^2)`` over the query
  tokens of a fixed held-out set: ``val`` for the curve and the steps to threshold, ``test`` for
  the final error (each its own seed, disjoint from every training seed).

No token feature depends on the cameras, so a model whose outputs ignore them can at best predict
``E[x_i | features] = E[R_i R_j^T] x_j + E[t_i - R_i R_j^T t_j]``, affine in ``x_j``: the
*chance* error is the RMSE of the least-squares affine fit of the target on ``x_j`` over the
held-out set (:func:`chance_error`; the errors of predicting ``x_j`` and the mean are recorded
too). GTA/PRoPE's value-output stream solves the task in one attention layer (values
``[x_j; 1]``, out ``= V_i V_j^-1 [x_j; 1]``).

The model (:class:`ProbeModel`): a linear embedding, ``layers`` blocks of multi-head attention
through :class:`mvdepth.pe.PEContext` plus an MLP (residual, no normalisation, which would
rescale the points), and a linear read-out at the query tokens. The MLP lets the model undo a
value-output transform that carries the camera injectively but not linearly (the paper's sense
of "identifiable"); ``mlp=False`` asks for the transfer from linear maps alone, which a group
representation such as GTA's or PRoPE's gives by construction. Trained with Adam on the
mean squared error, fresh random batches every step (data seeded by the run's seed, model by the
seed too: runs of one seed see the same batches whatever the encoding), warm-up then cosine
decay. Steps to threshold: the first evaluation step (every ``eval_every`` steps) at which the
validation error is at most ``threshold`` (default 10 %) times the validation set's chance.

:func:`run_grid` runs encodings x motions x seeds, appends one JSON row per run to
``results.jsonl`` (rows present are skipped: resumable) and writes ``table.md``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvdepth.errors import UserError
from mvdepth.eval.study import Hypotheses, Hypothesis, hypotheses_table
from mvdepth.geometry.camera import invert_extrinsics, make_extrinsics, rotation_translation
from mvdepth.pe import PEContext, parse_stream, resolve_encoding
from mvdepth.pe.spec import EncodingSpec
from mvdepth.utils.io import append_jsonl, atomic_path, read_jsonl, write_text_atomic
from mvdepth.utils.markdown import markdown_table

MOTIONS = ("rotation", "translation", "joint")
WORLDS = ("first", "random")
TARGETS = ("point", "camera")
"""``point``: view j's point in view i's frame (3 numbers); ``camera``: the relative camera
``V_i V_j^-1``, its top 3 x 4 block (12 numbers)."""
ROUTINGS = ("source", "free")
"""``source``: every token attends to exactly one key (a query token to its source token, a patch
token to itself), so the attention weights are identically 1 and the query-key stream cannot
carry the camera; ``free``: ordinary attention over every token (the task before the protocol's
amendment 1, in which a camera in qk alone gets far below chance)."""

GRID_ENCODINGS = (
    "none",
    "gta",
    "prope",
    "dppe_tadd",
    "dppe_dual",
    "qk=P+2D;vo=KRt",
    "qk=P+2D;vo=Rt",
    "qk=P+2D;vo=R",
    "qk=P+2D;vo=t",
    "qk=P+2D;vo=none",
)
"""The grid of ``docs/study-protocol.md``: the presets, the vo ablations (qk ``P+2D``) and the
negative control without a camera in vo (``qk=P+2D;vo=none``, beside ``none``)."""

EVAL_ENTROPY = {"val": 0x9E0B_E5E7, "test": 0x7E57_0B5E}
"""Entropy of the held-out sets' seeds: ``val`` (the curve, steps to threshold, and the task's
design), ``test`` (the final error, evaluated once after training). Training streams use the
run's seed with another spawn key, so none of them coincide."""

IMAGE_SIZE = (24, 32)
INTRINSICS = ((28.0, 0.0, 16.5), (0.0, 26.0, 11.0), (0.0, 0.0, 1.0))
"""Fixed pixel intrinsics of every view (``Kn != I``, so PRoPE's ``K`` is not a no-op)."""


class ProbeError(UserError, ValueError):
    """A probe that cannot run as asked (bad encoding, motion, seeds, or a results file that does
    not match); the message names the argument or file."""


@dataclass(frozen=True)
class ProbeConfig:
    """Everything that sets a probe run apart besides encoding, motion and seed."""

    views: int = 2
    grid: tuple[int, int] = (2, 2)
    code_dim: int = 16
    width: int = 64
    heads: int = 2
    layers: int = 2
    mlp: bool = True
    batch: int = 64
    steps: int = 1000
    lr: float = 3e-3
    warmup: int = 100
    eval_every: int = 100
    eval_scenes: int = 1024
    threshold: float = 0.1
    rotation_deg: float = 60.0
    centre_std: float = 1.0
    world: str = "first"
    target: str = "point"
    routing: str = "source"

    def check(self) -> None:
        for name in (
            "views", "code_dim", "width", "heads", "layers", "batch", "steps", "eval_every",
            "eval_scenes",
        ):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ProbeError(f"{name} must be an integer >= 1, got {value!r}")
        if self.views < 2:
            raise ProbeError(f"views must be >= 2 (the query needs another view), got {self.views}")
        if len(self.grid) != 2 or min(self.grid) < 1:
            raise ProbeError(f"grid must be two integers >= 1, got {self.grid!r}")
        if self.width % self.heads:
            raise ProbeError(f"width {self.width} is not a multiple of heads {self.heads}")
        if not (0 < self.threshold < 1):
            raise ProbeError(
                f"threshold must be a fraction of chance in (0, 1), got {self.threshold}"
            )
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ProbeError(f"lr must be a positive number, got {self.lr}")
        for name, allowed in (("world", WORLDS), ("target", TARGETS), ("routing", ROUTINGS)):
            value = getattr(self, name)
            if value not in allowed:
                raise ProbeError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")

    @property
    def head_dim(self) -> int:
        return self.width // self.heads

    @property
    def tokens_per_view(self) -> int:
        return 1 + self.grid[0] * self.grid[1]

    @property
    def target_dim(self) -> int:
        return 3 if self.target == "point" else 12

    def as_row(self) -> dict:
        row = asdict(self)
        row["grid"] = list(self.grid)
        return row


# -- geometry and data ---------------------------------------------------------------------------


def transfer_points(points: Tensor, viewmat_from: Tensor, viewmat_to: Tensor) -> Tensor:
    """Points ``(..., 3)`` in the camera frame of ``viewmat_from`` expressed in that of
    ``viewmat_to`` (world-to-camera ``(..., 4, 4)``): ``R_to R_from^T (x - t_from) + t_to``."""
    r_from, t_from = rotation_translation(viewmat_from)
    r_to, t_to = rotation_translation(viewmat_to)
    world = ((points - t_from).unsqueeze(-2) @ r_from).squeeze(-2)  # R_from^T (x - t_from)
    return (r_to @ world.unsqueeze(-1)).squeeze(-1) + t_to


def _random_rotations(n: int, generator: torch.Generator) -> Tensor:
    """``(n, 3, 3)`` Haar-random rotations (QR of Gaussian matrices, signs fixed)."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    return q * torch.sign(torch.linalg.det(q))[:, None, None]


def _axis_angle(axis_angle: Tensor) -> Tensor:
    """Rodrigues: ``(..., 3)`` axis times angle -> ``(..., 3, 3)`` rotations."""
    angle = axis_angle.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = (axis_angle / angle).unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(*x.shape, 3, 3)
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype)
    return eye + s * cross + (1 - c) * (cross @ cross)


def random_cameras(
    motion: str, scenes: int, views: int, generator: torch.Generator, config: ProbeConfig
) -> Tensor:
    """``(scenes, views, 4, 4)`` float64 world-to-camera matrices of a motion family."""
    if motion not in MOTIONS:
        raise ProbeError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")
    base = _random_rotations(scenes, generator)[:, None]  # (B, 1, 3, 3)
    if motion == "translation":
        rotation = base.expand(scenes, views, 3, 3)
    else:
        axis = F.normalize(
            torch.randn(scenes, views, 3, generator=generator, dtype=torch.float64), dim=-1
        )
        angle = torch.rand(scenes, views, 1, generator=generator, dtype=torch.float64)
        rotation = _axis_angle(axis * angle * math.radians(config.rotation_deg)) @ base
    centres = config.centre_std * torch.randn(
        scenes, views, 3, generator=generator, dtype=torch.float64
    )
    if motion == "rotation":
        centres = centres[:, :1].expand(scenes, views, 3)
    translation = -(rotation @ centres.unsqueeze(-1)).squeeze(-1)
    viewmats = make_extrinsics(rotation, translation)
    if config.world == "first":  # the world becomes view 0's camera frame
        viewmats = viewmats @ invert_extrinsics(viewmats[:, :1])
        viewmats[:, 0] = torch.eye(4, dtype=viewmats.dtype)  # exactly, not to rounding
    return viewmats


@dataclass
class ProbeBatch:
    """One batch of scenes. ``features``: ``(B, S * T, F)`` tokens, frame-major, the query token
    first in each view: ``[code (code_dim) | point (3) | is_query (1)]``; ``viewmats``,
    ``intrinsics``: ``(B, S, 4, 4)``, ``(B, S, 3, 3)`` float32; ``points``: ``(B, S, P, 3)`` patch
    points, each in its view's frame; ``source_view``, ``source_token``: ``(B, S)`` which view
    ``j`` and patch ``p`` the query of view ``i`` asks for; ``source_points``: ``(B, S, 3)`` that
    patch's point ``x_j``; ``targets``: ``(B, S, target_dim)``, ``x_i`` (target ``point``) or
    the relative camera ``V_i V_j^-1``'s top ``3 x 4`` block, row-major (target ``camera``);
    ``key_index``: ``(B, S * T)`` the one token each token attends to with routing ``source``
    (``None`` with routing ``free``)."""

    features: Tensor
    viewmats: Tensor
    intrinsics: Tensor
    points: Tensor
    source_view: Tensor
    source_token: Tensor
    source_points: Tensor
    targets: Tensor
    key_index: Tensor | None


def make_batch(
    motion: str, scenes: int, generator: torch.Generator, config: ProbeConfig
) -> ProbeBatch:
    """A batch of ``scenes`` random scenes of a motion family (see the module docstring)."""
    S, P, C = config.views, config.grid[0] * config.grid[1], config.code_dim
    viewmats = random_cameras(motion, scenes, S, generator, config)
    codes = torch.randn(scenes, S, P, C, generator=generator)
    unit = torch.rand(scenes, S, P, 3, generator=generator, dtype=torch.float64)
    points = unit * torch.tensor([2.0, 2.0, 2.0], dtype=torch.float64) + torch.tensor(
        [-1.0, -1.0, 1.0], dtype=torch.float64
    )
    # Source view: uniform among the other views; source patch: uniform.
    offset = torch.randint(1, S, (scenes, S), generator=generator)
    source_view = (torch.arange(S)[None] + offset) % S
    source_token = torch.randint(0, P, (scenes, S), generator=generator)
    b = torch.arange(scenes)[:, None]
    source_points = points[b, source_view, source_token]  # (B, S, 3)
    if config.target == "point":
        targets = transfer_points(source_points, viewmats[b, source_view], viewmats)
    else:
        relative = viewmats @ invert_extrinsics(viewmats[b, source_view])
        targets = relative[..., :3, :].reshape(scenes, S, 12)
    query = torch.zeros(scenes, S, 1, C + 4)
    query[..., :C] = codes[b, source_view, source_token].unsqueeze(2)
    query[..., -1] = 1.0
    patches = torch.cat([codes, points.float(), torch.zeros(scenes, S, P, 1)], dim=-1)
    features = torch.cat([query, patches], dim=2).view(scenes, S * (P + 1), C + 4)
    intrinsics = torch.tensor(INTRINSICS).expand(scenes, S, 3, 3).contiguous()
    key_index = None
    if config.routing == "source":  # patches see themselves, query i sees its source token
        T = P + 1
        key_index = torch.arange(S * T).repeat(scenes, 1)
        key_index[:, ::T] = source_view * T + 1 + source_token
    return ProbeBatch(
        features=features,
        viewmats=viewmats.float(),
        intrinsics=intrinsics,
        points=points,
        source_view=source_view,
        source_token=source_token,
        source_points=source_points,
        targets=targets,
        key_index=key_index,
    )


def _generator(entropy: int, spawn_key: tuple[int, ...]) -> torch.Generator:
    state = np.random.SeedSequence(entropy, spawn_key=spawn_key).generate_state(2, np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def train_generator(seed: int, motion: str) -> torch.Generator:
    """The training data stream of a seed (the same for every encoding: runs pair by seed)."""
    return _generator(seed, (MOTIONS.index(motion), 1))


def eval_batches(
    motion: str, config: ProbeConfig, split: str = "val", chunk: int = 256
) -> list[ProbeBatch]:
    """A fixed held-out set of a motion family (``config.eval_scenes`` scenes): ``split`` is
    ``"val"`` or ``"test"`` (:data:`EVAL_ENTROPY`)."""
    if split not in EVAL_ENTROPY:
        raise ProbeError(f"split must be one of {', '.join(EVAL_ENTROPY)}, got {split!r}")
    generator = _generator(EVAL_ENTROPY[split], (MOTIONS.index(motion), 0))
    sizes = [
        min(chunk, config.eval_scenes - start) for start in range(0, config.eval_scenes, chunk)
    ]
    return [make_batch(motion, n, generator, config) for n in sizes]


def baseline_errors(batches: Sequence[ProbeBatch]) -> dict[str, float | None]:
    """Camera-free predictors on ``batches``, as RMSE: ``chance`` (least-squares affine fit of
    the target on ``x_j``: the best any camera-free predictor does, up to the fit's sampling
    error), ``source`` (predict ``x_j``; None for the ``camera`` target), ``mean`` (predict the
    mean target)."""
    source = torch.cat([b.source_points.reshape(-1, 3) for b in batches]).double()
    target = torch.cat([b.targets.flatten(0, -2) for b in batches]).double()
    design = torch.cat([source, torch.ones(len(source), 1, dtype=source.dtype)], dim=1)
    fit = torch.linalg.lstsq(design, target).solution
    rmse = lambda pred: float(((pred - target) ** 2).sum(-1).mean().sqrt())  # noqa: E731
    return {
        "chance": rmse(design @ fit),
        "source": rmse(source) if target.shape[-1] == 3 else None,
        "mean": rmse(target.mean(0, keepdim=True)),
    }


def chance_error(batches: Sequence[ProbeBatch]) -> float:
    """The chance error: the best camera-free predictor's RMSE (:func:`baseline_errors`)."""
    return baseline_errors(batches)["chance"]


# -- encodings and model -------------------------------------------------------------------------


def probe_encoding(
    encoding: str | Mapping | EncodingSpec = "prope", qk: str | None = None, vo: str | None = None
) -> EncodingSpec:
    """The encoding of a run: a preset or ablation string, with ``qk`` / ``vo`` replacing its
    streams when given. Encodings that need the model to add ray maps are refused."""
    try:
        spec = resolve_encoding(encoding)
        if qk is not None or vo is not None:
            spec = replace(
                spec,
                qk=parse_stream(qk) if qk is not None else spec.qk,
                vo=parse_stream(vo) if vo is not None else spec.vo,
                name="",
            )
    except ValueError as error:
        raise ProbeError(str(error)) from None
    if spec.ray_map != "none":
        raise ProbeError(
            f"encoding '{spec}' adds ray maps to image patches, which the probe has none of; "
            "use its streams alone (e.g. --encoding rope)"
        )
    return spec


def encoding_label(spec: EncodingSpec) -> str:
    """A preset's name, else ``qk=<stream>;vo=<stream>[;options]``."""
    return str(spec)


class _Block(nn.Module):
    def __init__(self, width: int, heads: int, mlp: bool):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.mlp = (
            nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))
            if mlp
            else None
        )

    def forward(self, h: Tensor, context: PEContext, key_index: Tensor | None) -> Tensor:
        h = h + self.out(self.attend(h, context, key_index))
        return h if self.mlp is None else h + self.mlp(h)

    def attend(self, h: Tensor, context: PEContext, key_index: Tensor | None) -> Tensor:
        """``(B, N, W)`` attention output before the output projection; ``key_index``
        ``(B, N)``: each token's one key (routing ``source``), or None for full attention."""
        B, N, W = h.shape
        q, k, v = self.qkv(h).view(B, N, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        if key_index is None:
            attended = context.attention(q, k, v)
        else:
            # One key per query: the softmax (of any score grouping) is exactly 1 on it, so
            # attention is a gather of the encoded values; q and k cannot matter.
            v = context.encode_values(v)
            index = key_index[:, None, :, None].expand(B, self.heads, N, v.shape[-1])
            attended = context.decode(v.gather(2, index))
        return attended.transpose(1, 2).reshape(B, N, W)


class ProbeModel(nn.Module):
    """Embedding, ``layers`` attention + MLP blocks with the encoding, read-out at the query
    tokens; ``forward(batch) -> (B, S, target_dim)``."""

    def __init__(self, spec: EncodingSpec, config: ProbeConfig):
        super().__init__()
        spec.check_head_dim(config.head_dim)
        self.spec, self.config = spec, config
        self.embed = nn.Linear(config.code_dim + 4, config.width)
        self.blocks = nn.ModuleList(
            _Block(config.width, config.heads, config.mlp) for _ in range(config.layers)
        )
        self.head = nn.Linear(config.width, config.target_dim)

    def context(self, batch: ProbeBatch, validate: bool = False) -> PEContext:
        return PEContext(
            self.spec,
            head_dim=self.config.head_dim,
            grid_size=self.config.grid,
            viewmats=batch.viewmats,
            intrinsics=batch.intrinsics,
            image_size=IMAGE_SIZE,
            num_special_tokens=1,
            validate=validate,
        )

    def forward(self, batch: ProbeBatch) -> Tensor:
        context = self.context(batch)
        h = self.embed(batch.features)
        for block in self.blocks:
            h = block(h, context, batch.key_index)
        B, S, T = h.shape[0], self.config.views, self.config.tokens_per_view
        return self.head(h.view(B, S, T, -1)[:, :, 0])


@torch.no_grad()
def evaluate(model: ProbeModel, batches: Sequence[ProbeBatch]) -> float:
    """RMSE of the model's query outputs over ``batches``."""
    model.eval()
    total, count = 0.0, 0
    for batch in batches:
        error = (model(batch).double() - batch.targets) ** 2
        total += float(error.sum())
        count += error.shape[0] * error.shape[1]
    model.train()
    return math.sqrt(total / count)


# -- one run -------------------------------------------------------------------------------------


def run_probe(
    encoding: str | Mapping | EncodingSpec,
    motion: str,
    seed: int,
    config: ProbeConfig | None = None,
    *,
    qk: str | None = None,
    vo: str | None = None,
) -> dict:
    """Train and evaluate one probe run; returns its result row (see :func:`format_result`).

    The curve (every ``eval_every`` steps) and the steps to threshold are read on the ``val``
    set; ``final_error`` is the final model's error on the ``test`` set, evaluated once, beside
    that set's camera-free baselines (``chance``, ``source_error``, ``mean_error``)."""
    config = config or ProbeConfig()
    config.check()
    spec = probe_encoding(encoding, qk, vo)
    if motion not in MOTIONS:
        raise ProbeError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")
    if not isinstance(seed, int) or seed < 0:
        raise ProbeError(f"seed must be an integer >= 0, got {seed!r}")
    try:
        spec.check_head_dim(config.head_dim)
    except ValueError as error:
        raise ProbeError(f"{error} (head dim = width / heads)") from None
    held_out = eval_batches(motion, config, "val")
    threshold = config.threshold * chance_error(held_out)
    generator = train_generator(seed, motion)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = ProbeModel(spec, config)
    model.context(held_out[0], validate=True)  # the cameras are valid for the PE library
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)

    def schedule(step: int) -> float:
        if step < config.warmup:
            return (step + 1) / config.warmup
        progress = (step - config.warmup) / max(1, config.steps - config.warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    start = time.perf_counter()
    curve: list[list[float]] = []
    reached: int | None = None
    diverged = False
    for step in range(1, config.steps + 1):
        batch = make_batch(motion, config.batch, generator, config)
        loss = ((model(batch) - batch.targets.float()) ** 2).sum(-1).mean()
        if not torch.isfinite(loss):
            diverged = True
            curve.append([step, math.nan])
            break
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        if step % config.eval_every == 0 or step == config.steps:
            error = evaluate(model, held_out)
            curve.append([step, error])
            if reached is None and error <= threshold:
                reached = step
    test = eval_batches(motion, config, "test")
    baselines = baseline_errors(test)
    return {
        "encoding": encoding_label(spec),
        "qk": str(spec.qk),
        "vo": str(spec.vo),
        "motion": motion,
        "seed": seed,
        "final_error": math.nan if diverged else evaluate(model, test),
        "final_val_error": curve[-1][1],
        "chance": baselines["chance"],
        "source_error": baselines["source"],
        "mean_error": baselines["mean"],
        "threshold": threshold,
        "steps_to_threshold": reached,
        "diverged": diverged,
        "curve": curve,
        "seconds": round(time.perf_counter() - start, 2),
        "config": config.as_row(),
    }


def format_result(row: Mapping) -> str:
    """The one line a run ends with."""
    reached = row["steps_to_threshold"]
    return (
        f"probe: {row['encoding']} {row['motion']} seed {row['seed']}: final error "
        f"{row['final_error']:.4f} (chance {row['chance']:.4f}), steps to "
        f"{row['threshold']:.4f}: {'never' if reached is None else reached}"
    )


# -- the grid ------------------------------------------------------------------------------------


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,2,5"``, ``"3"`` or a mix (``"0-2,7"``) -> sorted distinct seeds."""
    seeds: set[int] = set()
    try:
        for part in str(text).replace(" ", "").split(","):
            if "-" in part:
                low, high = (int(x) for x in part.split("-"))
                if low > high:
                    raise ValueError
                seeds.update(range(low, high + 1))
            else:
                seeds.add(int(part))
    except ValueError:
        raise ProbeError(
            f"--seeds must look like 0-9 or 0,1,5 (integers >= 0), got {text!r}"
        ) from None
    if any(s < 0 for s in seeds):
        raise ProbeError(f"--seeds must be integers >= 0, got {text!r}")
    return sorted(seeds)


def _row_key(row: Mapping) -> tuple[str, str, int]:
    return row["encoding"], row["motion"], row["seed"]


def read_results(path: Path, config: ProbeConfig | None = None) -> list[dict]:
    """The rows of a results file; with ``config``, refuse a row made with another config."""
    rows = read_jsonl(path)
    for number, row in enumerate(rows, 1):
        if not isinstance(row, dict) or not {"encoding", "motion", "seed", "final_error"} <= set(
            row
        ):
            raise ProbeError(f"{path}: row {number} is not a probe result")
        if config is not None and row.get("config") != config.as_row():
            differ = sorted(
                k for k, v in config.as_row().items() if (row.get("config") or {}).get(k) != v
            )
            raise ProbeError(
                f"{path}: row {number} ({row['encoding']} {row['motion']} seed {row['seed']}) was "
                f"run with other settings ({', '.join(differ)}); use another --out"
            )
    return rows


def _grid_worker(args: tuple) -> dict:
    torch.set_num_threads(1)
    encoding, motion, seed, config = args
    return run_probe(encoding, motion, seed, config)


def run_grid(
    out: Path,
    seeds: Iterable[int],
    *,
    encodings: Sequence[str] = GRID_ENCODINGS,
    motions: Sequence[str] = MOTIONS,
    config: ProbeConfig | None = None,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run every encoding x motion x seed not yet in ``out/results.jsonl``, append each row as
    it finishes, then write ``out/table.md``. Returns ``{"ran", "skipped", "table"}``.

    ``progress``: where each run's line goes (e.g. ``tqdm.write``), beside a progress bar with
    an ETA; None runs silently."""
    config = config or ProbeConfig()
    config.check()
    seeds = list(seeds)
    labels = [encoding_label(probe_encoding(e)) for e in encodings]
    for motion in motions:
        if motion not in MOTIONS:
            raise ProbeError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = {_row_key(row) for row in read_results(results, config)}
    todo = [
        (encoding, motion, seed)
        for seed in seeds
        for motion in motions
        for encoding, label in zip(encodings, labels, strict=True)
        if (label, motion, seed) not in done
    ]
    skipped = len(labels) * len(motions) * len(seeds) - len(todo)

    from tqdm.auto import tqdm

    bar = tqdm(total=len(todo), desc="probe runs", unit="run", disable=progress is None)

    def record(row: dict) -> None:
        append_jsonl(results, [row])
        bar.update(1)
        if progress:
            progress(format_result(row))

    with bar:
        if jobs <= 1 or len(todo) <= 1:
            for encoding, motion, seed in todo:
                record(run_probe(encoding, motion, seed, config))
        else:
            import multiprocessing

            context = multiprocessing.get_context("spawn")  # no fork of a process with OpenMP
            with ProcessPoolExecutor(jobs, mp_context=context, initializer=_limit_threads) as pool:
                futures = [pool.submit(_grid_worker, (*item, config)) for item in todo]
                for future in as_completed(futures):
                    record(future.result())
    # The table reads the rows of this grid only (a results file may hold other seeds' rows).
    rows = [
        row
        for row in read_results(results, config)
        if row["seed"] in seeds and row["encoding"] in labels and row["motion"] in motions
    ]
    table = grid_table(rows, labels, list(motions))
    write_text_atomic(out / "table.md", table)
    if rows:
        plot_grid(rows, labels, list(motions), out / "probe.png")
    return {"ran": len(todo), "skipped": skipped, "table": table}


def plot_grid(
    rows: Sequence[Mapping], encodings: Sequence[str], motions: Sequence[str], path: Path
) -> Path:
    """The grid as a picture: per motion (a panel), each encoding's final test error over its
    seeds (dots; the bar is their mean), relative to chance (the dashed line at 1), on a log
    axis. Written atomically as PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(3.2 * len(motions), 0.35 * len(encodings) + 1.4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(motions), sharey=True, squeeze=False)[0]
    for ax, motion in zip(axes, motions, strict=True):
        for y, encoding in enumerate(encodings):
            cell = [r for r in rows if r["encoding"] == encoding and r["motion"] == motion]
            ratios = np.array([r["final_error"] / r["chance"] for r in cell], dtype=float)
            ratios = ratios[np.isfinite(ratios) & (ratios > 0)]
            if len(ratios):
                ax.barh(y, ratios.mean(), color="0.85", height=0.7)
                ax.plot(ratios, np.full(len(ratios), y), "o", ms=3, color="C0", alpha=0.7)
        ax.axvline(1.0, ls="--", color="k", lw=0.8)
        ax.set_xscale("log")
        ax.set_title(motion)
        ax.set_xlabel("final test error / chance")
        ax.grid(axis="x", which="both", alpha=0.3)
    axes[0].set_yticks(range(len(encodings)), encodings)
    axes[0].invert_yaxis()
    with atomic_path(path) as partial:
        figure.savefig(partial, dpi=120, format="png")
    return Path(path)


def _limit_threads() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


def _mean_std(values: list[float]) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.4f}"
    return f"{np.mean(values):.4f} ± {np.std(values, ddof=1):.4f}"


NEGATIVE_CONTROLS = ("none", "qk=P+2D;vo=none")
"""Encodings with no camera in the value-output stream: camera-free under routing ``source``."""
CONTROL_PASS = 0.95
"""A control passes when every seed's final error is at least this fraction of chance
(amendment 1 of the protocol)."""


def control_check(rows: Sequence[Mapping]) -> list[str]:
    """Markdown lines: per negative control and motion, the lowest final error / chance over
    its seeds, and whether the control passes (:data:`CONTROL_PASS`)."""
    lines = []
    # Rows are labelled as encoding_label writes the spec ("qk=P+2D" reads "qk=KRt+2D").
    for control in (encoding_label(probe_encoding(c)) for c in NEGATIVE_CONTROLS):
        for motion in MOTIONS:
            cell = [r for r in rows if r["encoding"] == control and r["motion"] == motion]
            if cell:
                ratios = [r["final_error"] / r["chance"] for r in cell]
                ratio = min(ratios)  # a diverged seed (NaN) fails the control
                passes = all(math.isfinite(x) for x in ratios) and ratio >= CONTROL_PASS
                verdict = "passes" if passes else "FAILS"
                lines.append(
                    f"- `{control}` on {motion}: lowest final error / chance {ratio:.3f} over "
                    f"{len(cell)} seeds: {verdict} (>= {CONTROL_PASS:g})"
                )
    return ["Negative controls:", "", *lines, ""] if lines else []


PROBE_HYPOTHESES = Hypotheses(
    tests=(
        Hypothesis("H2", "dppe_dual", "prope", equivalence=True),
        Hypothesis("H3", "dppe_tadd", "prope", equivalence=True),
    ),
    equivalence_margin=0.02,
)
"""The protocol's probe comparisons, per motion family: Holm over the six difference tests and,
separately, the six TOSTs at +-2 % of PRoPE's mean final error."""


def grid_table(rows: Sequence[Mapping], encodings: Sequence[str], motions: Sequence[str]) -> str:
    """Markdown: final error (mean ± std over seeds, n) per encoding x motion, the chance error
    of each motion, how many seeds reached the threshold (median steps), the negative controls'
    check (:func:`control_check`) and the protocol's comparisons (:data:`PROBE_HYPOTHESES`,
    paired by seed, per motion) when the grid has their encodings."""
    by_cell: dict[tuple[str, str], list[Mapping]] = {}
    for row in rows:
        by_cell.setdefault((row["encoding"], row["motion"]), []).append(row)
    chance = {}
    for row in rows:
        chance.setdefault(row["motion"], row["chance"])
    final_rows, steps_rows = [], []
    for encoding in encodings:
        final_cells, steps_cells = [encoding], [encoding]
        for motion in motions:
            cell = sorted(by_cell.get((encoding, motion), []), key=lambda r: r["seed"])
            errors = [r["final_error"] for r in cell]
            final_cells.append(f"{_mean_std(errors)} (n={len(cell)})" if cell else "–")
            steps = [r["steps_to_threshold"] for r in cell if r["steps_to_threshold"] is not None]
            median = f", median {int(np.median(steps))}" if steps else ""
            steps_cells.append(f"{len(steps)}/{len(cell)}{median}" if cell else "–")
        final_rows.append(final_cells)
        steps_rows.append(steps_cells)
    threshold = rows[0]["config"]["threshold"] if rows else ProbeConfig().threshold
    chance_row = ["chance"] + [f"{chance[m]:.4f}" if m in chance else "–" for m in motions]
    return "\n".join(
        [
            "# Identifiability probe",
            "",
            "Final held-out error (RMSE of the 3D point, mean ± std over seeds):",
            "",
            markdown_table(["encoding", *motions], [*final_rows, chance_row]),
            "",
            f"Seeds reaching {threshold:g} x chance (median steps among them):",
            "",
            markdown_table(["encoding", *motions], steps_rows),
            "",
            *control_check(rows),
            *_comparisons(rows, motions),
        ]
    )


def _comparisons(rows: Sequence[Mapping], motions: Sequence[str]) -> list[str]:
    needed = {name for h in PROBE_HYPOTHESES.tests for name in (h.encoding, h.reference)}
    if not needed <= {row["encoding"] for row in rows}:
        return []
    values: dict[str, dict[str, dict[int, float]]] = {m: {} for m in motions}
    for row in rows:
        if row["motion"] in values:
            by_seed = values[row["motion"]].setdefault(row["encoding"], {})
            by_seed[row["seed"]] = row["final_error"]
    return [hypotheses_table(values, PROBE_HYPOTHESES, source="final test error")]
