import pytest

from mvdepth.pe import ENCODINGS, PRESETS, CameraTerm, StreamSpec, parse_stream, resolve_encoding


def test_presets_are_the_documented_names():
    assert set(ENCODINGS) >= {"none", "rope", "gta", "prope", "dppe_tadd", "dppe_dual"}
    assert set(ENCODINGS) >= {"plucker", "ucpe", "ucpe_dual", "ucpe_tadd"}
    assert set(ENCODINGS) == set(PRESETS)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("none", StreamSpec()),
        ("2D", StreamSpec(rope=True)),
        ("2d", StreamSpec(rope=True)),
        ("P", StreamSpec(CameraTerm("matrix", "KRt"))),
        ("2D+P", StreamSpec(CameraTerm("matrix", "KRt"), rope=True)),
        ("KRt+2D", StreamSpec(CameraTerm("matrix", "KRt"), rope=True)),
        ("Kt + 2D", StreamSpec(CameraTerm("matrix", "Kt"), rope=True)),
        ("dual(P)+2D", StreamSpec(CameraTerm("dual", "KRt"), rope=True)),
        ("tadd", StreamSpec(CameraTerm("tadd", "KR", "Kt"))),
        ("tadd(KRt)+2D", StreamSpec(CameraTerm("tadd", "KR", "Kt"), rope=True)),
        ("tadd(KR,t)+2D", StreamSpec(CameraTerm("tadd", "KR", "t"), rope=True)),
        ("tadd(R,t)", StreamSpec(CameraTerm("tadd", "R", "t"))),
    ],
)
def test_parse_stream(text, expected):
    assert parse_stream(text) == expected
    assert parse_stream(str(expected)) == expected  # str() round-trips


@pytest.mark.parametrize(
    "text", ["", "2D+2D", "P+Rt", "X", "dual(KX)", "tadd(K,t)", "tadd(KR,R)", "KtR"]
)
def test_parse_stream_rejects_bad_terms(text):
    with pytest.raises(ValueError):
        parse_stream(text)


def test_resolve_encoding_forms_agree():
    preset = resolve_encoding("dppe_tadd")
    assert str(preset.qk) == "KRt+2D" and str(preset.vo) == "tadd(KR,Kt)+2D"
    mapping = resolve_encoding({"qk": "P+2D", "vo": "tadd+2D"})
    assert (mapping.qk, mapping.vo) == (preset.qk, preset.vo)
    text = resolve_encoding("qk=P+2D;vo=tadd(KR,Kt)+2D")
    assert (text.qk, text.vo) == (preset.qk, preset.vo)
    assert resolve_encoding({"name": "prope"}).name == "prope"
    with pytest.raises(ValueError, match="unknown encoding"):
        resolve_encoding("propee")
    with pytest.raises(ValueError, match="needs the keys qk and vo"):
        resolve_encoding({"qk": "P"})
    with pytest.raises(ValueError, match="needs the keys qk and vo"):
        resolve_encoding({"qk": "P", "vo": "P", "camera": "ray"})  # a typo of an option


def test_ablation_grid_is_expressible():
    """Tables 1-3 of the paper: qk x vo over {none, 2D, P, P+2D}; vo camera parts (+2D)."""
    grid = ["none", "2D", "P", "P+2D"]
    specs = {(qk, vo): resolve_encoding({"qk": qk, "vo": vo}) for qk in grid for vo in grid}
    assert len({(s.qk, s.vo) for s in specs.values()}) == 16
    for parts in ("KRt", "Rt", "KR", "Kt", "K", "R", "t"):
        for vo in (parts, parts + "+2D"):
            spec = resolve_encoding({"qk": "P+2D", "vo": vo})
            assert spec.vo.camera == CameraTerm("matrix", parts)


def test_layout_and_head_dim_checks():
    assert parse_stream("P+2D").layout(64) == (32, 32)
    assert parse_stream("P").layout(64) == (64, 0)
    assert parse_stream("2D").layout(48) == (0, 48)
    resolve_encoding("dppe_tadd").check_head_dim(64)  # 32 = 5 six-blocks + 2 passed through
    resolve_encoding("prope").check_head_dim(48)
    with pytest.raises(ValueError, match="multiple of 4"):
        resolve_encoding("prope").check_head_dim(36)
    with pytest.raises(ValueError, match="RoPE"):
        resolve_encoding("rope").check_head_dim(18)
    with pytest.raises(ValueError, match="6-block"):
        resolve_encoding({"qk": "none", "vo": "tadd+2D"}).check_head_dim(8)


def test_camera_cancels_within_frame():
    for name in ENCODINGS:
        spec = resolve_encoding(name)
        assert spec.camera_cancels_within_frame == (spec.cameras == "frame"), name
    assert not resolve_encoding({"qk": "tadd+2D", "vo": "none"}).camera_cancels_within_frame


def test_ray_space_presets():
    ucpe, dual, tadd = (resolve_encoding(n) for n in ("ucpe", "ucpe_dual", "ucpe_tadd"))
    assert all(s.cameras == "ray" and s.rope_positions == "angles" for s in (ucpe, dual, tadd))
    assert (str(ucpe.qk), str(ucpe.vo)) == ("Rt+2D", "Rt+2D")  # PRoPE's streams, no K
    assert (str(dual.qk), str(dual.vo)) == ("dual(Rt)+2D", "dual(Rt)+2D")
    assert (str(tadd.qk), str(tadd.vo)) == ("Rt+2D", "tadd(R,t)+2D")
    plucker = resolve_encoding("plucker")
    assert plucker.ray_map == "plucker" and (plucker.qk, plucker.vo) == (
        resolve_encoding("rope").qk,
        resolve_encoding("rope").vo,
    )
    assert not plucker.uses_cameras  # its cameras enter the tokens, not the attention


def test_options_round_trip_and_reject_bad_values():
    spec = resolve_encoding(
        {"qk": "Rt+2D", "vo": "tadd(R,t)", "cameras": "ray", "rope_positions": "angles",
         "angle_scale": "2.5"}
    )  # fmt: skip
    assert spec.angle_scale == 2.5
    assert str(spec) == "qk=Rt+2D;vo=tadd(R,t);cameras=ray;rope_positions=angles;angle_scale=2.5"
    assert resolve_encoding(str(spec)) == spec
    assert str(resolve_encoding({"qk": "2D", "vo": "none"})) == "qk=2D;vo=none"
    bad = [
        ({"cameras": "rays"}, "cameras='rays'"),
        ({"rope_positions": "angle"}, "rope_positions='angle'"),
        ({"ray_map": "plücker"}, "ray_map"),
        ({"angle_scale": "-1"}, "angle_scale must be a positive"),
        ({"angle_scale": "big"}, "angle_scale must be a number"),
        ({"cameras": "ray", "qk": "KRt+2D"}, "names K"),
        ({"cameras": "ray", "vo": "tadd(R,Kt)"}, "names K"),
        ({"cameras": "ray", "qk": "2D", "vo": "none"}, "needs a camera term"),
        ({"rope_positions": "angles", "qk": "Rt", "vo": "Rt"}, "needs a 2D term"),
    ]
    for options, message in bad:
        with pytest.raises(ValueError, match=message):
            resolve_encoding({"qk": "Rt+2D", "vo": "Rt+2D", **options})
