"""Performance regression guards that count instead of timing: no N x N attention matrix in
forward or backward, memory linear in the number of frames, optional torch.compile exact."""

import warnings

import pytest
import torch

from mvdepth.bench.guard import ShapeRecorder, square_shapes
from mvdepth.bench.measure import PeakMemory, random_cameras
from mvdepth.config import compose
from mvdepth.model import build_model
from mvdepth.pe import ENCODINGS
from mvdepth.pe.reference import naive_multiview_attention
from mvdepth.train.loss import DepthLoss

SIZE = (28, 42)  # a 2 x 3 patch grid: 5 special tokens + 6 patches = 11 tokens per frame
TOKENS = 11


def tiny(pe: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        return build_model(compose(["model=tiny", f"pe={pe}"]))


def inputs(frames: int):
    generator = torch.Generator().manual_seed(frames)
    images = torch.rand(1, frames, 3, *SIZE, generator=generator)
    return images, *random_cameras(1, frames, SIZE, generator)


def train_step(model, images, extrinsics, intrinsics):
    model.train()
    out = model(images, extrinsics, intrinsics)
    target = torch.ones_like(out["depth"])
    DepthLoss()(out["depth"], target, torch.ones_like(target, dtype=torch.bool))["loss"].backward()


@pytest.mark.parametrize("pe", [p for p in ENCODINGS if p != "none"])
def test_no_attention_matrix_in_forward_or_backward(pe):
    frames = 7  # 77 global tokens: no other dim of the model is 77 (or 11)
    model = tiny(pe)
    with ShapeRecorder() as recorder:
        train_step(model, *inputs(frames))
        with torch.no_grad():
            model.eval()(*inputs(frames))
    assert len(recorder.shapes) > 500  # it saw the whole computation
    assert square_shapes(recorder.shapes, frames * TOKENS) == []
    assert square_shapes(recorder.shapes, TOKENS) == []


def test_the_guard_sees_a_materialised_attention_matrix():
    q = torch.randn(1, 2, 77, 16, dtype=torch.float64)
    with ShapeRecorder() as recorder:
        naive_multiview_attention(
            q, q, q, encoding="rope", viewmats=None, intrinsics=None, image_size=None,
            grid_size=(7, 11),
        )  # fmt: skip
    assert (1, 2, 77, 77) in square_shapes(recorder.shapes, 77)


@pytest.mark.parametrize("pe", ["rope", "dppe_dual"])
def test_memory_grows_linearly_with_frames(pe):
    """Peak tensor memory (exact CPU allocation peak) at 2, 4, 8 frames lies on a line."""
    model = tiny(pe)
    peaks = {"inference": [], "train": []}
    for frames in (2, 4, 8):
        batch = inputs(frames)
        with torch.no_grad(), PeakMemory("cpu") as memory:
            model.eval().aggregate(*batch)
        peaks["inference"].append(memory.peak_bytes)
        model.zero_grad(set_to_none=True)
        with PeakMemory("cpu") as memory:
            train_step(model, *batch)
        peaks["train"].append(memory.peak_bytes)
    for kind, (p2, p4, p8) in peaks.items():
        assert p2 < p4 < p8, (kind, peaks)
        # Linear: the step from 4 to 8 frames is twice the step from 2 to 4 (N^2 would be 4x).
        ratio = (p8 - p4) / (p4 - p2)
        assert 1.7 < ratio < 2.3, (kind, ratio, peaks)


def test_compiled_blocks_match_eager():
    model = tiny("dppe_dual")
    images, extrinsics, intrinsics = inputs(3)
    train_step(model, images, extrinsics, intrinsics)
    eager = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    with torch.no_grad():
        expected = model.eval()(images, extrinsics, intrinsics)["depth"]
    model.zero_grad(set_to_none=True)
    model.aggregator.compile_blocks(backend="aot_eager")  # what inductor would trace, fast
    with torch.no_grad():
        got = model.eval()(images, extrinsics, intrinsics)["depth"]
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    train_step(model, images, extrinsics, intrinsics)
    names = {n for n, p in model.named_parameters() if p.grad is not None}
    assert names == set(eager)
    for name, p in model.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(p.grad, eager[name], rtol=1e-4, atol=1e-6)
    assert set(model.state_dict()) == set(tiny("dppe_dual").state_dict())


def test_camera_check_can_be_left_to_the_caller(monkeypatch):
    model = tiny("prope").eval()
    batch = inputs(2)

    def refuse(*args, **kwargs):
        raise AssertionError("validated in the forward")

    monkeypatch.setattr("mvdepth.model.depth_model.validate_cameras", refuse)
    with pytest.raises(AssertionError, match="validated"), torch.no_grad():
        model(*batch)
    model.check_cameras = False
    with torch.no_grad():
        assert model(*batch)["depth"].shape == (1, 2, *SIZE)


def test_camera_matrices_and_rope_tables_are_built_once_per_forward(monkeypatch):
    from mvdepth.pe import attention

    counts = {"cameras": 0, "rope": 0}
    cameras_init, rope_tables = attention._FrameCameras.__init__, attention.rope_tables

    def count_cameras(self, *args, **kwargs):
        counts["cameras"] += 1
        cameras_init(self, *args, **kwargs)

    def count_rope(*args, **kwargs):
        counts["rope"] += 1
        return rope_tables(*args, **kwargs)

    monkeypatch.setattr(attention._FrameCameras, "__init__", count_cameras)
    monkeypatch.setattr(attention, "rope_tables", count_rope)
    model = tiny("dppe_dual").eval()  # 4 frame + 4 global blocks, all with the PE
    with torch.no_grad():
        model(*inputs(3))
    # dppe_dual's qk and vo streams share one RoPE layout: one table for all 8 blocks.
    assert counts == {"cameras": 1, "rope": 1}
