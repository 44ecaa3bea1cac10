"""The identifiability probe: its target, its batches, its chance level, its training, its CLI
and its resumable grid (tiny settings; the real runs are in docs/probe.md)."""

import json
import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from mvdepth.eval import probe
from mvdepth.eval.probe import (
    ProbeConfig,
    ProbeError,
    ProbeModel,
    baseline_errors,
    eval_batches,
    make_batch,
    probe_encoding,
    random_cameras,
    run_grid,
    run_probe,
    transfer_points,
)
from mvdepth.eval.probe_cli import main
from mvdepth.geometry import invert_extrinsics, make_extrinsics
from mvdepth.pe import resolve_encoding
from mvdepth.utils.io import read_jsonl

TINY = ProbeConfig(steps=6, eval_every=3, eval_scenes=32, batch=8)


def _rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=torch.float64))
    return q * torch.sign(torch.linalg.det(q))[:, None, None]


def test_target_is_the_point_seen_from_the_other_camera():
    g = torch.Generator().manual_seed(0)
    n = 50
    view_i = make_extrinsics(_rotations(n, g), torch.randn(n, 3, generator=g, dtype=torch.float64))
    view_j = make_extrinsics(_rotations(n, g), torch.randn(n, 3, generator=g, dtype=torch.float64))
    world = torch.randn(n, 3, generator=g, dtype=torch.float64)
    homogeneous = torch.cat([world, torch.ones(n, 1, dtype=world.dtype)], -1)[..., None]
    in_j = (view_j @ homogeneous)[:, :3, 0]
    in_i = (view_i @ homogeneous)[:, :3, 0]
    assert torch.allclose(transfer_points(in_j, view_j, view_i), in_i, atol=1e-12)
    # The same as the relative camera V_i V_j^-1 acting on [x_j; 1].
    relative = view_i @ invert_extrinsics(view_j)
    lifted = torch.cat([in_j, torch.ones(n, 1, dtype=in_j.dtype)], -1)[..., None]
    assert torch.allclose((relative @ lifted)[:, :3, 0], in_i, atol=1e-12)


def test_batches_targets_and_motion_families():
    config = ProbeConfig()
    for motion in probe.MOTIONS:
        batch = make_batch(motion, 16, torch.Generator().manual_seed(1), config)
        S, P = config.views, config.grid[0] * config.grid[1]
        assert batch.features.shape == (16, S * (P + 1), config.code_dim + 4)
        rotation, translation = batch.viewmats[..., :3, :3].double(), batch.viewmats[..., :3, 3]
        centres = -(rotation.transpose(-1, -2) @ translation.double()[..., None])[..., 0]
        same_centre = torch.allclose(centres, centres[:, :1].expand_as(centres), atol=1e-5)
        same_rotation = torch.allclose(rotation, rotation[:, :1].expand_as(rotation), atol=1e-6)
        assert same_centre == (motion == "rotation")
        assert same_rotation == (motion == "translation")
        # World = view 0's frame; the query token carries its source's code; targets check out.
        assert torch.allclose(batch.viewmats[:, 0], torch.eye(4))
        features = batch.features.view(16, S, P + 1, -1)
        b = torch.arange(16)[:, None]
        source = features[b, batch.source_view, 1 + batch.source_token]
        assert torch.equal(features[:, :, 0, : config.code_dim], source[..., : config.code_dim])
        assert torch.allclose(
            source[..., config.code_dim : -1].double(), batch.source_points, atol=1e-6
        )
        assert (batch.source_view != torch.arange(S)).all()
        expected = transfer_points(
            batch.source_points,
            batch.viewmats[b, batch.source_view].double(),
            batch.viewmats.double(),
        )
        assert torch.allclose(batch.targets, expected, atol=1e-4)
        # Routing "source": a query token's one key is its source token, a patch's is itself.
        T = P + 1
        keys = batch.key_index.view(16, S, T)
        assert torch.equal(keys[:, :, 0], batch.source_view * T + 1 + batch.source_token)
        assert torch.equal(
            keys[:, :, 1:], torch.arange(S * T).view(S, T)[None, :, 1:].expand_as(keys[:, :, 1:])
        )


def test_camera_target_is_the_relative_camera():
    config = replace(ProbeConfig(), target="camera")
    batch = make_batch("joint", 8, torch.Generator().manual_seed(5), config)
    b = torch.arange(8)[:, None]
    relative = batch.viewmats.double() @ invert_extrinsics(
        batch.viewmats[b, batch.source_view].double()
    )
    assert batch.targets.shape == (8, config.views, 12)
    assert torch.allclose(batch.targets.view(8, -1, 3, 4), relative[..., :3, :], atol=1e-5)
    # Acting on [x_j; 1] it gives the point target of the same scenes.
    point = make_batch("joint", 8, torch.Generator().manual_seed(5), ProbeConfig())
    lifted = torch.cat([batch.source_points, torch.ones(8, config.views, 1).double()], -1)
    moved = (batch.targets.view(8, -1, 3, 4).double() @ lifted[..., None])[..., 0]
    assert torch.allclose(moved, point.targets, atol=1e-5)
    errors = baseline_errors(eval_batches("joint", replace(config, eval_scenes=256)))
    assert errors["source"] is None and errors["chance"] <= errors["mean"] + 1e-9
    model = ProbeModel(probe_encoding("gta"), config)
    assert model(batch).shape == (8, config.views, 12)


def test_source_routing_is_one_key_attention_and_shuts_qk_out():
    config = ProbeConfig()
    batch = make_batch("joint", 8, torch.Generator().manual_seed(6), config)
    B, N = batch.features.shape[:2]
    # The gather equals attention with a mask of one key per query (here for PRoPE).
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = ProbeModel(probe_encoding("prope"), config)
    context, block = model.context(batch), model.blocks[0]
    h = model.embed(batch.features)
    q, k, v = block.qkv(h).view(B, N, 3, config.heads, -1).permute(2, 0, 3, 1, 4)
    mask = torch.zeros(B, 1, N, N, dtype=torch.bool)
    mask[torch.arange(B)[:, None], 0, torch.arange(N)[None], batch.key_index] = True
    masked = context.decode(
        F.scaled_dot_product_attention(*context.encode(q, k, v), attn_mask=mask)
    )
    routed = block.attend(h, context, batch.key_index)
    assert torch.allclose(masked.transpose(1, 2).reshape(B, N, -1), routed, atol=1e-6)
    # The negative control (camera in qk only) does not see the cameras, and is `none` exactly.
    other = random_cameras("joint", 8, config.views, torch.Generator().manual_seed(7), config)
    moved = replace(batch, viewmats=other.float())
    outputs = {}
    for name in ("none", "qk=P+2D;vo=none", "prope"):
        with torch.random.fork_rng():
            torch.manual_seed(0)
            net = ProbeModel(probe_encoding(name), config)
        outputs[name] = net(batch), net(moved)
    assert torch.equal(*outputs["qk=P+2D;vo=none"])
    assert torch.equal(outputs["qk=P+2D;vo=none"][0], outputs["none"][0])
    assert not torch.allclose(*outputs["prope"])
    # With free routing the same control does see them (the leak of amendment 1).
    free = replace(config, routing="free")
    free_batch = make_batch("joint", 8, torch.Generator().manual_seed(6), free)
    assert free_batch.key_index is None
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = ProbeModel(probe_encoding("qk=P+2D;vo=none"), free)
    assert not torch.allclose(net(free_batch), net(replace(free_batch, viewmats=other.float())))


def test_random_world_leaves_targets_but_not_cameras():
    config = replace(ProbeConfig(), world="random")
    first = make_batch("joint", 8, torch.Generator().manual_seed(2), ProbeConfig())
    random = make_batch("joint", 8, torch.Generator().manual_seed(2), config)
    assert torch.allclose(first.targets, random.targets, atol=1e-9)
    assert not torch.allclose(first.viewmats, random.viewmats)


def test_chance_is_the_best_camera_free_error():
    config = replace(ProbeConfig(), eval_scenes=4096)
    # Translation only: x_i = x_j + R (c_j - c_i), c ~ N(0, s^2 I): E[x_i | x_j] = x_j and the
    # residual has variance 2 s^2 per axis, so chance = sqrt(6) s (an independent computation).
    baselines = baseline_errors(eval_batches("translation", config))
    assert baselines["chance"] == pytest.approx(math.sqrt(6) * config.centre_std, rel=0.03)
    assert baselines["source"] == pytest.approx(baselines["chance"], rel=0.01)
    # A camera-free model (encoding none) cannot see the cameras: its outputs do not move when
    # they change, so its error is bounded below by chance (the conditional mean is affine in x_j).
    batch = make_batch("joint", 8, torch.Generator().manual_seed(3), config)
    other = random_cameras("joint", 8, config.views, torch.Generator().manual_seed(4), config)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = ProbeModel(probe_encoding("none"), config)
    moved = replace(batch, viewmats=other.float())
    assert torch.equal(model(batch), model(moved))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        gta = ProbeModel(probe_encoding("gta"), config)
    assert not torch.allclose(gta(batch), gta(moved))
    for motion in probe.MOTIONS:
        errors = baseline_errors(eval_batches(motion, replace(config, eval_scenes=512)))
        assert errors["chance"] <= min(errors["source"], errors["mean"]) + 1e-9


def test_a_few_steps_reduce_the_loss_for_gta():
    config = replace(ProbeConfig(), steps=60, eval_every=30, eval_scenes=128)
    row = run_probe("gta", "joint", 0, config)
    first, last = row["curve"][0][1], row["curve"][-1][1]
    assert last < first < row["chance"] * 1.2 and not row["diverged"]
    assert row["final_val_error"] == last and row["final_error"] < row["chance"]
    # The curve and threshold are the validation set's; the final error and chance the test's.
    val = eval_batches("joint", config, "val")
    assert row["threshold"] == pytest.approx(0.1 * probe.chance_error(val))
    assert row["chance"] == pytest.approx(probe.chance_error(eval_batches("joint", config, "test")))
    assert row["chance"] != pytest.approx(probe.chance_error(val), rel=1e-6)


def test_grid_encodings_are_valid_and_bad_ones_refused():
    for encoding in probe.GRID_ENCODINGS:
        spec = probe_encoding(encoding)
        spec.check_head_dim(ProbeConfig().head_dim)
        assert spec == resolve_encoding(encoding)
    assert str(probe_encoding("prope", vo="Rt")) == "qk=KRt+2D;vo=Rt"
    assert probe_encoding("qk=P+2D;vo=t").vo.camera.parts == "t"
    for bad in ("nope", "plucker"):
        with pytest.raises(ProbeError):
            probe_encoding(bad)
    with pytest.raises(ProbeError, match="motion"):
        run_probe("gta", "spin", 0, TINY)


def test_cli_one_line_and_json(tmp_path, capsys):
    rows = tmp_path / "rows.jsonl"
    args = ["--steps", "4", "--eval-every", "2", "--eval-scenes", "16", "--batch", "4"]
    main(["--encoding", "gta", "--motion", "rotation", "--seed", "1", "--json", str(rows), *args])
    main(["--qk", "P+2D", "--vo", "none", "--motion", "rotation", "--json", str(rows), *args])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    pattern = (
        r"^probe: {} rotation seed {}: final error \d+\.\d{{4}} \(chance \d+\.\d{{4}}\), "
        r"steps to \d+\.\d{{4}}: (\d+|never)$"
    )
    import re

    assert re.match(pattern.format("gta", 1), lines[0])
    assert re.match(pattern.format(re.escape("qk=KRt+2D;vo=none"), 0), lines[1])
    recorded = read_jsonl(rows)
    assert [r["encoding"] for r in recorded] == ["gta", "qk=KRt+2D;vo=none"]
    assert recorded[0]["config"]["steps"] == 4 and len(recorded[0]["curve"]) == 2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--encoding", "nope"], "unknown encoding 'nope'"),
        (["--motion", "spin"], "unknown motion 'spin'"),
        (["--vo", "Q"], "unknown term 'Q'"),
        (["--grid"], "--grid needs --out"),
        (["--grid", "--out", "x", "--seeds", "a-b"], "--seeds must look like"),
        (["--steps", "0"], "--steps: must be an integer >= 1"),
        (["--threshold", "2"], "--threshold: must be a number in (0, 1)"),
        (["--routing", "all"], "--routing: invalid choice: 'all'"),
    ],
)
def test_cli_bad_arguments_are_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mvdepth-probe: ") and message in err and "\n" not in err


def test_grid_writes_rows_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "grid"
    kwargs = dict(
        encodings=["none", "gta", "qk=P+2D;vo=none"],
        motions=["translation"],
        config=TINY,
        progress=None,
    )
    first = run_grid(out, [0], **kwargs)
    assert (first["ran"], first["skipped"]) == (3, 0)
    rows = read_jsonl(out / "results.jsonl")
    assert {(r["encoding"], r["motion"], r["seed"]) for r in rows} == {
        ("none", "translation", 0), ("gta", "translation", 0),
        ("qk=KRt+2D;vo=none", "translation", 0),
    }  # fmt: skip
    table = (out / "table.md").read_text()
    assert "| none |" in table and "| gta |" in table and "| chance |" in table
    none = next(r for r in rows if r["encoding"] == "none")
    ratio = none["final_error"] / none["chance"]
    assert f"- `none` on translation: lowest final error / chance {ratio:.3f} over 1 seeds" in table
    verdict = "passes" if ratio >= 0.95 else "FAILS"
    assert f"{verdict} (>= 0.95)" in table
    assert "- `qk=KRt+2D;vo=none` on translation: lowest final error / chance" in table
    # Again: nothing runs (rows present are skipped).
    monkeypatch.setattr(probe, "run_probe", lambda *a, **k: pytest.fail("ran a finished row"))
    again = run_grid(out, [0], **kwargs)
    assert (again["ran"], again["skipped"]) == (0, 3)
    assert len(read_jsonl(out / "results.jsonl")) == 3
    # Rows made with other settings are refused, not mixed into the table.
    with pytest.raises(ProbeError, match="other settings"):
        run_grid(out, [0], **{**kwargs, "config": replace(TINY, steps=7)})
    # A torn last line (a run killed mid-write) is skipped, its row run again.
    with open(out / "results.jsonl", "a") as f:
        f.write(json.dumps({"encoding": "gta"})[:5])
    monkeypatch.undo()
    resumed = run_grid(out, [0, 1], **{**kwargs, "encodings": ["gta"]})
    assert (resumed["ran"], resumed["skipped"]) == (1, 1)


def test_grid_table_reports_the_protocol_comparisons(tmp_path):
    encodings = ["prope", "dppe_dual", "dppe_tadd"]
    result = run_grid(
        tmp_path, [0, 1, 2], encodings=encodings, motions=["rotation", "joint"], config=TINY,
        progress=None,
    )  # fmt: skip
    table = result["table"]
    assert "### Pre-registered hypotheses: final test error" in table
    rows = read_jsonl(tmp_path / "results.jsonl")
    error = {(r["encoding"], r["motion"], r["seed"]): r["final_error"] for r in rows}
    diff = [error["dppe_dual", "joint", s] - error["prope", "joint", s] for s in range(3)]
    # H2 on joint: the paired mean difference, and Holm over 2 tests x 2 motions.
    line = next(x for x in table.splitlines() if x.startswith("| H2 | joint |"))
    assert f"{sum(diff) / 3:+.4f}" in line
    assert "over the 4 difference tests" in table
    from PIL import Image

    with Image.open(tmp_path / "probe.png") as picture:  # the grid as a figure, one panel a motion
        assert picture.format == "PNG" and picture.width > picture.height > 100
