"""Camera-aware positional encodings for multi-view attention.

Public API (stable names):

- :data:`ENCODINGS`: the preset names (``none``, ``rope``, ``plucker``, ``gta``, ``prope``,
  ``dppe_tadd``, ``dppe_dual``, ``ucpe``, ``ucpe_dual``, ``ucpe_tadd``); :data:`PRESETS` maps each
  to its ``qk`` and ``vo`` streams and options (:data:`ENCODING_OPTIONS`).
- :func:`multiview_attention`: one attention call with an encoding.
- :class:`PEContext`: per-forward state (camera matrices, RoPE tables) shared by all layers.
- :func:`resolve_encoding`, :class:`EncodingSpec`, :func:`parse_stream`: the ablation syntax.
- :func:`naive_multiview_attention`: float64 per-pair reference, for tests.
- :mod:`mvdepth.pe.rays`: token rays (UCPE's world-to-ray frames, angles) and Plücker ray maps.
"""

from mvdepth.pe.attention import PEContext, multiview_attention
from mvdepth.pe.reference import naive_multiview_attention
from mvdepth.pe.rope import apply_rope, grid_positions, rope_tables
from mvdepth.pe.spec import (
    CAMERA_PARTS,
    ENCODING_OPTIONS,
    ENCODINGS,
    PRESETS,
    CameraTerm,
    EncodingSpec,
    StreamSpec,
    parse_stream,
    resolve_encoding,
)

__all__ = [
    "CAMERA_PARTS",
    "ENCODING_OPTIONS",
    "ENCODINGS",
    "PRESETS",
    "CameraTerm",
    "EncodingSpec",
    "PEContext",
    "StreamSpec",
    "apply_rope",
    "grid_positions",
    "multiview_attention",
    "naive_multiview_attention",
    "parse_stream",
    "resolve_encoding",
    "rope_tables",
]
