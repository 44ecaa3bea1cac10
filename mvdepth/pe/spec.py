"""What a positional encoding is: a query-key stream and a value-output stream.

Each stream is written as a short string, terms joined by ``+`` (order does not matter):

``none``
    identity.
``2D``
    VGGT's 2D RoPE on the patch grid.
``KRt`` (alias ``P``), ``Rt``, ``KR``, ``Kt``, ``K``, ``R``, ``t``
    a per-frame 4x4 camera matrix made of the named parts, applied to consecutive 4-blocks:
    ``X = lift(Kn^[K]) @ [[R^[R], t^[t]], [0, 1]]``; ``KRt`` is PRoPE's ``P = lift(Kn) @ viewmat``,
    ``Rt`` is GTA's ``viewmat``.
``dual(<parts>)``
    the dual (contragredient) matrix ``X^-T`` of the parts, e.g. ``dual(KRt)`` (DPPE dual).
``tadd``, ``tadd(<rot>,<trans>)``
    DPPE tAdd: 6-blocks ``[rot(3) | trans(3)]``, multiplicative ``A`` on ``rot``, additive ``b`` on
    ``trans``. ``<rot>`` is ``KR`` or ``R`` (``A = Kn R`` or ``R``), ``<trans>`` is ``Kt`` or ``t``
    (``b = Kn t`` or ``t``). ``tadd`` means ``tadd(KR,Kt)``, the authors' code; the paper's text
    writes ``tadd(KR,t)`` (translation without ``Kn``).

A stream with a camera term and ``2D`` puts the camera part on the first half of the head dims and
RoPE on the second half; a stream with only one of them puts it on all head dims.

The paper's ablations are spelled ``qk`` x ``vo`` in ``{none, 2D, P, P+2D}`` (Tables 1-2) and
``vo`` in ``{KRt, Rt, KR, Kt, K, R, t, none}`` each ``+2D`` with ``qk = P+2D`` (Table 3).

Options say where the streams' cameras and positions come from, whether rays also enter the
tokens (the ray-space encodings of the paper's extended comparison), and how tAdd's scores
combine:

``cameras``
    ``frame`` (default): one world-to-camera matrix and one ``Kn`` per frame. ``ray``: UCPE's
    relative ray encoding, one rigid world-to-ray frame per token (z along the ray through the
    patch centre, no intrinsics, so camera terms may not name ``K``).
``rope_positions``
    ``grid`` (default): the patch row and column. ``angles``: the token ray's elevation and
    azimuth in radians times ``angle_scale``, as UCPE's ``rope_precompute_coeffs`` (its released
    Wan pipeline passes no such coefficients and so falls back to the patch grid: ``grid``).
``tadd_attention``
    ``joint`` (default, the authors' code): one softmax over the whole head. ``blockwise`` (the
    paper's appendix A, for tAdd on q/k as in its Table 4b): the rotation and translation dims
    get separate scores, softmaxes and ``1/sqrt(dims)`` (see :meth:`EncodingSpec.score_groups`).
``ray_map``
    ``none`` (default); ``plucker``: per-pixel Plücker rays ``(d, c x d)`` in the (normalised)
    world frame, patchified and added to the patch tokens by a zero-initialised linear embedding
    (the model owns it, see :mod:`mvdepth.model.ray_embedding`); ``camray``: the same with each
    camera at the world origin (directions in the camera frame, zero moments; PRoPE's CamRay).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from mvdepth.errors import UserError


class EncodingError(UserError, ValueError):
    """A PE stream, option or preset that does not describe an encoding (the message names it)."""


CAMERA_PARTS = ("KRt", "Rt", "KR", "Kt", "K", "R", "t")
_PART_ALIASES = {"P": "KRt"}

CameraKind = Literal["matrix", "dual", "tadd"]
CAMERA_SOURCES = ("frame", "ray")
ROPE_POSITIONS = ("grid", "angles")
RAY_MAPS = ("none", "plucker", "camray")
TADD_ATTENTION = ("joint", "blockwise")
ENCODING_OPTIONS = ("cameras", "rope_positions", "angle_scale", "ray_map", "tadd_attention")


@dataclass(frozen=True)
class CameraTerm:
    """The camera part of a stream.

    Attributes:
        kind: ``matrix`` (``X``), ``dual`` (``X^-T``) or ``tadd`` (decoupled 6-blocks).
        parts: for ``matrix``/``dual``, which of ``K``, ``R``, ``t`` build ``X`` (one of
            :data:`CAMERA_PARTS`); for ``tadd``, the rotation parts (``KR`` or ``R``).
        translation: ``tadd`` only: ``Kt`` (``b = Kn t``) or ``t`` (``b = t``).
    """

    kind: CameraKind
    parts: str
    translation: str = ""

    def __str__(self) -> str:
        if self.kind == "matrix":
            return self.parts
        if self.kind == "dual":
            return f"dual({self.parts})"
        return f"tadd({self.parts},{self.translation})"


@dataclass(frozen=True)
class StreamSpec:
    """One stream (query-key or value-output) of an encoding."""

    camera: CameraTerm | None = None
    rope: bool = False

    def __str__(self) -> str:
        terms = ([str(self.camera)] if self.camera else []) + (["2D"] if self.rope else [])
        return "+".join(terms) or "none"

    @property
    def is_identity(self) -> bool:
        return self.camera is None and not self.rope

    def layout(self, head_dim: int) -> tuple[int, int]:
        """Return ``(camera_dims, rope_dims)``: camera on ``[0:c]``, RoPE on ``[c:c+r]``.

        Dims after ``c + r`` pass through; only tAdd leaves any (``c mod 6``, inside ``[0:c]``).
        """
        if self.camera is not None and self.rope:
            return head_dim // 2, head_dim // 2
        if self.camera is not None:
            return head_dim, 0
        if self.rope:
            return 0, head_dim
        return 0, 0

    def check_head_dim(self, head_dim: int, name: str) -> None:
        """Raise ``ValueError`` if ``head_dim`` does not fit this stream."""
        if self.camera is not None and self.rope and head_dim % 2:
            raise EncodingError(f"head dim {head_dim} must be even for {name} stream '{self}'")
        camera_dims, rope_dims = self.layout(head_dim)
        if self.camera is not None:
            if self.camera.kind == "tadd" and camera_dims < 6:
                raise EncodingError(
                    f"head dim {head_dim} leaves {camera_dims} camera dims for {name} stream "
                    f"'{self}'; tAdd needs at least one 6-block"
                )
            if self.camera.kind != "tadd" and camera_dims % 4:
                raise EncodingError(
                    f"head dim {head_dim} leaves {camera_dims} camera dims for {name} stream "
                    f"'{self}'; they must be a multiple of 4"
                )
        if self.rope and (rope_dims % 4 or rope_dims == 0):
            raise EncodingError(
                f"head dim {head_dim} leaves {rope_dims} RoPE dims for {name} stream '{self}'; "
                "2D RoPE needs a multiple of 4 (two axes of rotate-half pairs)"
            )


@dataclass(frozen=True)
class EncodingSpec:
    """A positional encoding: independent query-key (``qk``) and value-output (``vo``) streams,
    and where their cameras and positions come from (options in the module docstring)."""

    qk: StreamSpec
    vo: StreamSpec
    name: str = ""
    cameras: str = "frame"
    rope_positions: str = "grid"
    angle_scale: float = 1.0
    ray_map: str = "none"
    tadd_attention: str = "joint"

    def __post_init__(self) -> None:
        for field, allowed in (
            ("cameras", CAMERA_SOURCES),
            ("rope_positions", ROPE_POSITIONS),
            ("ray_map", RAY_MAPS),
            ("tadd_attention", TADD_ATTENTION),
        ):
            if getattr(self, field) not in allowed:
                raise EncodingError(
                    f"encoding option {field}={getattr(self, field)!r}: expected one of "
                    f"{', '.join(allowed)}"
                )
        if not (isinstance(self.angle_scale, int | float) and 0 < self.angle_scale < math.inf):
            raise EncodingError(f"angle_scale must be a positive number, got {self.angle_scale!r}")
        streams = (self.qk, self.vo)
        if self.cameras == "ray":
            if not any(s.camera for s in streams):
                raise EncodingError("cameras=ray needs a camera term in the qk or vo stream")
            for role, stream in zip(("qk", "vo"), streams, strict=True):
                camera = stream.camera
                if camera and "K" in camera.parts + camera.translation:
                    raise EncodingError(
                        f"{role} stream '{stream}' names K, but ray frames (cameras=ray) have no "
                        "intrinsics; use Rt, R or t (e.g. tadd(R,t))"
                    )
        if self.rope_positions == "angles" and not any(s.rope for s in streams):
            raise EncodingError("rope_positions=angles needs a 2D term in the qk or vo stream")
        if self.tadd_attention == "blockwise":
            tadd_qk = self.qk.camera is not None and self.qk.camera.kind == "tadd"
            vo_fits = self.vo.is_identity or (
                self.vo.camera is not None
                and self.vo.camera.kind == "tadd"
                and self.vo.rope == self.qk.rope
            )
            if not tadd_qk or not vo_fits:
                raise EncodingError(
                    f"tadd_attention=blockwise splits the scores into tAdd's rotation and "
                    f"translation dims: it needs tadd on qk and on vo with the same 2D term (or "
                    f"a plain vo), got qk={self.qk} vo={self.vo}"
                )

    def score_groups(self, head_dim: int) -> tuple[list[int], list[int]] | None:
        """``tadd_attention=blockwise``: the head dims of the rotation scores and of the
        translation scores (each gets its own softmax and ``1/sqrt(len)``); else ``None``.

        The translation group is the ``trans`` half of every 6-block; the rotation group is
        everything else: the ``rot`` halves, the dims tAdd passes through and the 2D RoPE dims
        (the paper's appendix A leaves RoPE out; here it joins the multiplicative block). With
        ``tadd+2D`` at head dim 64 that is 47 and 15 dims."""
        if self.tadd_attention != "blockwise":
            return None
        camera_dims, _ = self.qk.layout(head_dim)
        trans = [6 * n + 3 + i for n in range(camera_dims // 6) for i in range(3)]
        taken = set(trans)
        return [d for d in range(head_dim) if d not in taken], trans

    def __str__(self) -> str:
        if self.name:
            return self.name
        options = [
            f"{field}={getattr(self, field)}"
            for field in ENCODING_OPTIONS
            if getattr(self, field) != _DEFAULTS[field]
        ]
        return ";".join([f"qk={self.qk}", f"vo={self.vo}", *options])

    @property
    def uses_cameras(self) -> bool:
        """Whether the attention needs cameras (camera terms, or RoPE on ray angles)."""
        return (
            self.qk.camera is not None
            or self.vo.camera is not None
            or self.rope_positions == "angles"
        )

    @property
    def per_token(self) -> bool:
        """Whether cameras or RoPE positions differ between the tokens of one frame."""
        return self.cameras == "ray" or self.rope_positions == "angles"

    @property
    def camera_cancels_within_frame(self) -> bool:
        """Whether the camera parts are the identity when all tokens share one camera.

        True for every matrix/dual stream and for tAdd on values/outputs with per-frame cameras.
        tAdd on queries/keys adds ``-b_j . k_j`` to the scores, which does not cancel; ray frames
        differ token by token.
        """
        tadd_qk = self.qk.camera is not None and self.qk.camera.kind == "tadd"
        return not tadd_qk and self.cameras == "frame"

    def check_head_dim(self, head_dim: int) -> None:
        self.qk.check_head_dim(head_dim, "qk")
        self.vo.check_head_dim(head_dim, "vo")


_DEFAULTS = {field: EncodingSpec.__dataclass_fields__[field].default for field in ENCODING_OPTIONS}


_TERM_RE = re.compile(r"^(dual|tadd)\((.*)\)$")


def parse_stream(text: str) -> StreamSpec:
    """Parse a stream string (grammar in the module docstring)."""
    if not isinstance(text, str) or not text.strip():
        raise EncodingError(f"a PE stream must be a non-empty string, got {text!r}")
    camera: CameraTerm | None = None
    rope = False
    for raw in text.replace(" ", "").split("+"):
        term = raw
        if term.lower() == "none":
            continue
        if term.lower() == "2d":
            if rope:
                raise EncodingError(f"PE stream {text!r} names 2D twice")
            rope = True
            continue
        new = _parse_camera_term(term, text)
        if camera is not None:
            raise EncodingError(f"PE stream {text!r} has two camera terms; use one")
        camera = new
    return StreamSpec(camera=camera, rope=rope)


def _parse_camera_term(term: str, text: str) -> CameraTerm:
    match = _TERM_RE.match(term)
    if term == "tadd":
        return CameraTerm("tadd", "KR", "Kt")
    if match is None:
        parts = _PART_ALIASES.get(term, term)
        if parts not in CAMERA_PARTS:
            raise EncodingError(
                f"unknown term {term!r} in PE stream {text!r}; expected none, 2D, one of "
                f"{', '.join(CAMERA_PARTS)} (or P), dual(<parts>) or tadd(<rot>,<trans>)"
            )
        return CameraTerm("matrix", parts)
    kind, inner = match.groups()
    if kind == "dual":
        parts = _PART_ALIASES.get(inner, inner)
        if parts not in CAMERA_PARTS:
            raise EncodingError(f"dual() takes one of {', '.join(CAMERA_PARTS)}, got {inner!r}")
        return CameraTerm("dual", parts)
    pieces = inner.split(",")
    if inner in ("KRt", "P"):
        pieces = ["KR", "Kt"]
    if len(pieces) != 2 or pieces[0] not in ("KR", "R") or pieces[1] not in ("Kt", "t"):
        raise EncodingError(
            f"tadd takes (<rot>,<trans>) with rot in KR, R and trans in Kt, t; got tadd({inner})"
        )
    return CameraTerm("tadd", pieces[0], pieces[1])


def _read_presets() -> dict[str, dict]:
    """The named encodings, defined once: the files of ``mvdepth/configs/pe/`` (their comments
    say what each is and where it comes from), all but the free ``ablation`` point."""
    from omegaconf import OmegaConf

    from mvdepth.config import CONFIG_DIR

    presets = {}
    for path in sorted((CONFIG_DIR / "pe").glob("*.yaml")):
        if path.stem == "ablation":
            continue
        preset = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
        if preset.pop("name", None) != path.stem:
            raise EncodingError(f"{path}: its name must be {path.stem!r}")
        presets[path.stem] = preset
    return presets


PRESETS: dict[str, dict] = _read_presets()
"""Named encodings: ``name -> {"qk": stream, "vo": stream, options...}``, read from
``mvdepth/configs/pe/<name>.yaml`` (``pe=<name>`` on any command line)."""

ENCODINGS: tuple[str, ...] = tuple(PRESETS)


def resolve_encoding(encoding: str | EncodingSpec | Mapping) -> EncodingSpec:
    """Turn a preset name, a mapping or a spec into an :class:`EncodingSpec`.

    Mappings are ``{"qk": ..., "vo": ..., [name], [options]}`` (as Hydra configs write them) or
    ``{"name": <preset>}``; a string ``"qk=<stream>;vo=<stream>[;<option>=<value>]"`` works too.
    """
    if isinstance(encoding, EncodingSpec):
        return encoding
    if isinstance(encoding, str):
        if encoding in PRESETS:
            return resolve_encoding({**PRESETS[encoding], "name": encoding})
        if "=" in encoding:
            fields = dict(item.split("=", 1) for item in encoding.split(";") if item)
            return resolve_encoding(fields)
        raise EncodingError(
            f"unknown encoding {encoding!r}; presets are {', '.join(ENCODINGS)}, or pass "
            "'qk=<stream>;vo=<stream>'"
        )
    if isinstance(encoding, Mapping):
        keys = set(encoding) - {"name"}
        if not keys:
            return resolve_encoding(encoding["name"])
        unknown = keys - {"qk", "vo", *ENCODING_OPTIONS}
        if not {"qk", "vo"} <= keys or unknown:
            raise EncodingError(
                f"an encoding mapping needs the keys qk and vo (optionally name, "
                f"{', '.join(ENCODING_OPTIONS)}), got {sorted(encoding)}"
            )
        options = {field: encoding[field] for field in ENCODING_OPTIONS if field in encoding}
        if "angle_scale" in options:
            try:
                options["angle_scale"] = float(options["angle_scale"])
            except (TypeError, ValueError):
                raise EncodingError(
                    f"angle_scale must be a number, got {options['angle_scale']!r}"
                ) from None
        return EncodingSpec(
            parse_stream(str(encoding["qk"])),
            parse_stream(str(encoding["vo"])),
            name=str(encoding.get("name", "") or ""),
            **{k: v if k == "angle_scale" else str(v) for k, v in options.items()},
        )
    raise EncodingError(
        f"encoding must be a preset name, a mapping or an EncodingSpec, got {encoding!r}"
    )
