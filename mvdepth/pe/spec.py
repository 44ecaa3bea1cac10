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
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

CAMERA_PARTS = ("KRt", "Rt", "KR", "Kt", "K", "R", "t")
_PART_ALIASES = {"P": "KRt"}

CameraKind = Literal["matrix", "dual", "tadd"]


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
            raise ValueError(f"head dim {head_dim} must be even for {name} stream '{self}'")
        camera_dims, rope_dims = self.layout(head_dim)
        if self.camera is not None:
            if self.camera.kind == "tadd" and camera_dims < 6:
                raise ValueError(
                    f"head dim {head_dim} leaves {camera_dims} camera dims for {name} stream "
                    f"'{self}'; tAdd needs at least one 6-block"
                )
            if self.camera.kind != "tadd" and camera_dims % 4:
                raise ValueError(
                    f"head dim {head_dim} leaves {camera_dims} camera dims for {name} stream "
                    f"'{self}'; they must be a multiple of 4"
                )
        if self.rope and (rope_dims % 4 or rope_dims == 0):
            raise ValueError(
                f"head dim {head_dim} leaves {rope_dims} RoPE dims for {name} stream '{self}'; "
                "2D RoPE needs a multiple of 4 (two axes of rotate-half pairs)"
            )


@dataclass(frozen=True)
class EncodingSpec:
    """A positional encoding: independent query-key (``qk``) and value-output (``vo``) streams."""

    qk: StreamSpec
    vo: StreamSpec
    name: str = ""

    def __str__(self) -> str:
        return self.name or f"qk={self.qk};vo={self.vo}"

    @property
    def uses_cameras(self) -> bool:
        return self.qk.camera is not None or self.vo.camera is not None

    @property
    def camera_cancels_within_frame(self) -> bool:
        """Whether the camera parts are the identity when all tokens share one camera.

        True for every matrix/dual stream and for tAdd on values/outputs. tAdd on queries/keys
        adds ``-b_j . k_j`` to the scores, which does not cancel.
        """
        return self.qk.camera is None or self.qk.camera.kind != "tadd"

    def check_head_dim(self, head_dim: int) -> None:
        self.qk.check_head_dim(head_dim, "qk")
        self.vo.check_head_dim(head_dim, "vo")


_TERM_RE = re.compile(r"^(dual|tadd)\((.*)\)$")


def parse_stream(text: str) -> StreamSpec:
    """Parse a stream string (grammar in the module docstring)."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"a PE stream must be a non-empty string, got {text!r}")
    camera: CameraTerm | None = None
    rope = False
    for raw in text.replace(" ", "").split("+"):
        term = raw
        if term.lower() == "none":
            continue
        if term.lower() == "2d":
            if rope:
                raise ValueError(f"PE stream {text!r} names 2D twice")
            rope = True
            continue
        new = _parse_camera_term(term, text)
        if camera is not None:
            raise ValueError(f"PE stream {text!r} has two camera terms; use one")
        camera = new
    return StreamSpec(camera=camera, rope=rope)


def _parse_camera_term(term: str, text: str) -> CameraTerm:
    match = _TERM_RE.match(term)
    if term == "tadd":
        return CameraTerm("tadd", "KR", "Kt")
    if match is None:
        parts = _PART_ALIASES.get(term, term)
        if parts not in CAMERA_PARTS:
            raise ValueError(
                f"unknown term {term!r} in PE stream {text!r}; expected none, 2D, one of "
                f"{', '.join(CAMERA_PARTS)} (or P), dual(<parts>) or tadd(<rot>,<trans>)"
            )
        return CameraTerm("matrix", parts)
    kind, inner = match.groups()
    if kind == "dual":
        parts = _PART_ALIASES.get(inner, inner)
        if parts not in CAMERA_PARTS:
            raise ValueError(f"dual() takes one of {', '.join(CAMERA_PARTS)}, got {inner!r}")
        return CameraTerm("dual", parts)
    pieces = inner.split(",")
    if inner in ("KRt", "P"):
        pieces = ["KR", "Kt"]
    if len(pieces) != 2 or pieces[0] not in ("KR", "R") or pieces[1] not in ("Kt", "t"):
        raise ValueError(
            f"tadd takes (<rot>,<trans>) with rot in KR, R and trans in Kt, t; got tadd({inner})"
        )
    return CameraTerm("tadd", pieces[0], pieces[1])


PRESETS: dict[str, tuple[str, str]] = {
    "none": ("none", "none"),
    "rope": ("2D", "none"),  # VGGT: RoPE on q and k over all head dims
    "gta": ("Rt+2D", "Rt+2D"),
    "prope": ("KRt+2D", "KRt+2D"),
    "dppe_tadd": ("KRt+2D", "tadd(KR,Kt)+2D"),  # PRoPE on q/k, as the authors' code and paper
    "dppe_dual": ("dual(KRt)+2D", "dual(KRt)+2D"),
}
"""Named encodings: ``name -> (qk stream, vo stream)``."""

ENCODINGS: tuple[str, ...] = tuple(PRESETS)


def resolve_encoding(encoding: str | EncodingSpec | Mapping) -> EncodingSpec:
    """Turn a preset name, a ``{"qk": ..., "vo": ...}`` mapping or a spec into an EncodingSpec.

    Mappings may also be ``{"name": <preset>}`` (as Hydra configs write them); a string
    ``"qk=<stream>;vo=<stream>"`` is accepted too.
    """
    if isinstance(encoding, EncodingSpec):
        return encoding
    if isinstance(encoding, str):
        if encoding in PRESETS:
            qk, vo = PRESETS[encoding]
            return EncodingSpec(parse_stream(qk), parse_stream(vo), name=encoding)
        if "=" in encoding:
            fields = dict(item.split("=", 1) for item in encoding.split(";") if item)
            return resolve_encoding(fields)
        raise ValueError(
            f"unknown encoding {encoding!r}; presets are {', '.join(ENCODINGS)}, or pass "
            "'qk=<stream>;vo=<stream>'"
        )
    if isinstance(encoding, Mapping):
        keys = set(encoding) - {"name"}
        if not keys:
            return resolve_encoding(encoding["name"])
        if keys != {"qk", "vo"}:
            raise ValueError(
                f"an encoding mapping needs exactly the keys qk and vo (and optionally name), "
                f"got {sorted(encoding)}"
            )
        return EncodingSpec(
            parse_stream(str(encoding["qk"])),
            parse_stream(str(encoding["vo"])),
            name=str(encoding.get("name", "") or ""),
        )
    raise ValueError(
        f"encoding must be a preset name, a mapping or an EncodingSpec, got {encoding!r}"
    )
