"""lt-align: planted rigid offsets come back; tiles without overlap or structure are refused, not guessed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from toolkit.align import AlignOptions, align_campaigns, register_tile, write_report
from toolkit.geometry.transforms import TileTransforms, load_transforms
from toolkit.strips import collect_strips
from toolkit.errors import InputError
from toolkit.io.las import read_points, write_points
from toolkit.records import PointCloud

E0, N0 = 550_000.0, 5_800_025.0   # a UTM-like origin: the float64 path must keep millimetres there
CAR = 13


def street(rng, n: int, length: float = 100.0, x0: float = 0.0) -> np.ndarray:
    """Points on a street corridor along x: road, two facades with recessed windows, poles."""
    parts = []
    m = n // 5
    parts.append(np.c_[rng.uniform(x0, x0 + length, 2 * m), rng.uniform(-10, 10, 2 * m), np.zeros(2 * m)])
    for side in (-1, 1):
        x = rng.uniform(x0, x0 + length, m)
        z = rng.uniform(0, 10, m)
        # Windows every 4 m, 0.3 m deep: faces across x keep ICP from sliding along the street.
        win = ((x % 4.0) > 1.0) & ((x % 4.0) < 2.5) & (z > 3) & (z < 5)
        parts.append(np.c_[x, side * (10.0 + 0.3 * win), z])
        nw = m // 4
        xw = x0 + np.floor(rng.uniform(0, length / 4, nw)) * 4 + rng.choice([1.0, 2.5], nw)
        parts.append(np.c_[xw, side * (10 + rng.uniform(0, 0.3, nw)), rng.uniform(3, 5, nw)])
    k = m // 3
    poles = x0 + 3.5 + 7.0 * rng.integers(0, int(length // 7), k)
    a = rng.uniform(0, 2 * np.pi, k)
    parts.append(np.c_[poles + 0.15 * np.cos(a), 7.0 + 0.15 * np.sin(a), rng.uniform(0, 5, k)])
    return np.concatenate(parts)


def box(rng, n: int, centre, size) -> np.ndarray:
    p = rng.uniform(-0.5, 0.5, (n, 3))
    ax = rng.integers(0, 3, n)
    p[np.arange(n), ax] = np.sign(p[np.arange(n), ax]) * 0.5
    return np.asarray(centre) + p * np.asarray(size)


def offset_matrix(rng, shift: float = 0.3, angle_deg: float = 0.05) -> np.ndarray:
    """A georeferencing error: small rotation about the street centre plus a shift."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * np.radians(angle_deg)).as_matrix()
    T[:3, 3] = rng.uniform(-shift, shift, 3) * [1, 1, 0.3]
    C = np.eye(4)
    C[:3, 3] = [E0 + 50, N0, 0]
    return C @ T @ np.linalg.inv(C)


def make_campaigns(root: Path, n_campaigns: int = 3, n_points: int = 120_000, seed: int = 0,
                   offsets: list | None = None, length: float = 100.0, noise: float = 0.003):
    """Strips <root>/<campaign>/strip_0.laz with planted offsets; one moving car per campaign.

    Returns (truth offsets {campaign: 4x4 observed_from_true}, moving car centres per campaign).
    """
    rng = np.random.default_rng(seed)
    truth, cars = {}, {}
    for c in range(n_campaigns):
        name = f"c{c}"
        T = np.eye(4) if offsets is None and c == 0 else (offset_matrix(rng) if offsets is None else offsets[c])
        static = street(rng, n_points, length)
        # Floating 0.45 m above the road so that its voxels never share the road's.
        car_centre = (rng.uniform(10, length - 10), rng.uniform(-6, 6), 1.2)
        car = box(rng, n_points // 30, car_centre, (4.0, 1.8, 1.5))
        pts = np.concatenate([static, car])
        labels = np.r_[np.full(len(static), 0, np.uint8), np.full(len(car), CAR, np.uint8)]
        inst = np.r_[np.zeros(len(static), np.uint32), np.full(len(car), 100 + c, np.uint32)]
        pts = pts + rng.normal(0, noise, pts.shape) + [E0, N0, 0]
        obs = pts @ T[:3, :3].T + T[:3, 3]
        order = rng.permutation(len(obs))
        pc = PointCloud.from_fields(x=obs[order, 0], y=obs[order, 1], z=obs[order, 2],
                                    gps_time=np.arange(len(obs), dtype=float), campaign_id=np.full(len(obs), c),
                                    gt_label=labels[order], gt_instance=inst[order])
        (root / name).mkdir(parents=True, exist_ok=True)
        write_points(root / name / "strip_0.laz", pc)
        truth[name] = T
        cars[name] = car_centre
    return truth, cars


def transform_error(M: np.ndarray, expected: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """(largest point displacement [m] over points ``at``, rotation angle [deg]) of M vs expected."""
    D = M @ np.linalg.inv(expected)
    moved = at @ D[:3, :3].T + D[:3, 3]
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.abs(moved - at).max()), float(ang)


@pytest.fixture(scope="module")
def campaigns3(tmp_path_factory):
    root = tmp_path_factory.mktemp("align3")
    truth, cars = make_campaigns(root, 3)
    return root, truth, cars


def test_register_tile_recovers_a_planted_offset(rng):
    target = street(rng, 60_000, 50.0)
    target = target + rng.normal(0, 0.003, target.shape)
    T = offset_matrix(rng)
    src_true = street(rng, 60_000, 50.0)
    src_true = src_true + rng.normal(0, 0.003, src_true.shape) + [E0, N0, 0]
    target = target + [E0, N0, 0]
    source = src_true @ T[:3, :3].T + T[:3, 3]
    res = register_tile(source, target, AlignOptions(min_points=200))
    assert res.status == "aligned", res.message
    assert res.converged and res.fitness > 0.8
    err_m, err_deg = transform_error(np.asarray(res.matrix), np.linalg.inv(T), target[::500])
    assert err_m < 0.01 and err_deg < 0.01


def test_a_plain_road_is_degenerate_not_aligned(rng):
    # Only a flat road: x/y shifts and the heading are unobservable, so the tile must be refused.
    road = np.c_[rng.uniform(0, 40, 40_000), rng.uniform(-10, 10, 40_000), rng.normal(0, 0.003, 40_000)]
    other = np.c_[rng.uniform(0, 40, 40_000), rng.uniform(-10, 10, 40_000), rng.normal(0, 0.003, 40_000)]
    res = register_tile(other + [0.2, 0.1, 0.05], road, AlignOptions(min_points=200))
    assert res.status == "degenerate", (res.status, res.constraint)
    assert res.matrix == tuple(tuple(float(v) for v in r) for r in np.eye(4))


def test_too_few_points_is_reported(rng):
    pts = street(rng, 300, 50.0)
    res = register_tile(pts, pts, AlignOptions(min_points=500))
    assert res.status == "too_little_overlap" and not res.aligned


def test_campaigns_align_to_truth_per_tile(campaigns3, tmp_path):
    root, truth, cars = campaigns3
    strips, names, _ = collect_strips(inputs=[root])
    assert names == ["c0", "c1", "c2"]
    report = align_campaigns(strips, names, None, AlignOptions(min_points=300), tmp_path)
    probe = np.c_[np.linspace(E0 + 5, E0 + 95, 20), np.linspace(N0 - 9, N0 + 9, 20), np.linspace(0, 9, 20)]
    for name in ("c1", "c2"):
        tiles = [t for t in report.tiles if t.campaign == name and t.tile[0] in (11000, 11001)]
        assert len(tiles) == 2 and all(t.aligned for t in tiles), [(t.status, t.message) for t in tiles]
        # Slivers pushed over the street's end by the offset are reported, not aligned.
        slivers = [t for t in report.tiles if t.campaign == name and t.tile[0] not in (11000, 11001)]
        assert all(t.status == "too_little_overlap" for t in slivers)
        expected = truth["c0"] @ np.linalg.inv(truth[name])
        for t in tiles:
            inside = probe[(np.floor(probe[:, 0] / 50) == t.tile[0])]
            err_m, err_deg = transform_error(np.asarray(t.matrix), expected, inside)
            assert err_m < 0.01, (name, t.tile, err_m)
            assert err_deg < 0.01, (name, t.tile, err_deg)
    paths = write_report(report, tmp_path)
    ref, transforms = load_transforms(paths["transforms"])
    assert ref == "c0" and set(transforms) == {"c0", "c1", "c2"}
    data = json.loads(paths["report"].read_text())
    assert {"reference", "aligned"} <= {t["status"] for t in data["tiles"]}
    assert "c1" in paths["markdown"].read_text()
    # Applying the written transforms to c1's observed points lands them on the truth frame of c0.
    pts = read_points(root / "c1" / "strip_0.laz")
    xyz = pts.xyz[:5000]
    xyz = xyz[np.isin(np.floor(xyz[:, 0] / 50), (11000, 11001))]   # the sliver tile stays unaligned
    moved = transforms["c1"].apply(xyz)
    expect = xyz @ (truth["c0"] @ np.linalg.inv(truth["c1"]))[:3, :3].T + (truth["c0"] @ np.linalg.inv(truth["c1"]))[:3, 3]
    assert np.abs(moved - expect).max() < 0.01


def test_dynamic_labels_are_dropped_from_samples(campaigns3, tmp_path):
    from toolkit.align import voxel_sample_strip as sample_strip

    root, _, _ = campaigns3
    strips, _, _ = collect_strips(inputs=[root])
    s = sample_strip(strips[0], str(tmp_path), 0.1, 50.0, (0.0, 0.0))
    n_car = int((read_points(strips[0].path)["gt_label"] == CAR).sum())
    assert s.dynamic_dropped == n_car > 0
    s2 = sample_strip(strips[0], str(tmp_path / "b"), 0.1, 50.0, (0.0, 0.0), label_field="none")
    assert s2.dynamic_dropped == 0 and s2.samples > s.samples


def test_campaign_far_away_means_another_crs(tmp_path):
    rng = np.random.default_rng(3)
    for name, shift in (("a", 0.0), ("b", 32_000.0)):
        p = street(rng, 5000, 50.0) + [E0 + shift, N0, 0]
        (tmp_path / name).mkdir()
        write_points(tmp_path / name / "s.laz", PointCloud.from_fields(x=p[:, 0], y=p[:, 1], z=p[:, 2]))
    strips, names, _ = collect_strips(inputs=[tmp_path])
    with pytest.raises(InputError, match="km from the reference.*coordinate systems"):
        align_campaigns(strips, names, None, AlignOptions(), tmp_path)


def test_campaign_without_overlap_gets_a_clear_message(tmp_path):
    rng = np.random.default_rng(4)
    for name, shift in (("a", 0.0), ("b", 300.0)):
        p = street(rng, 5000, 50.0) + [E0 + shift, N0, 0]
        (tmp_path / name).mkdir()
        write_points(tmp_path / name / "s.laz", PointCloud.from_fields(x=p[:, 0], y=p[:, 1], z=p[:, 2]))
    strips, names, _ = collect_strips(inputs=[tmp_path])
    with pytest.raises(InputError, match="does not overlap the reference"):
        align_campaigns(strips, names, None, AlignOptions(), tmp_path)


def test_different_epsg_is_refused(tmp_path):
    rng = np.random.default_rng(5)
    for name, epsg in (("a", 25832), ("b", 25833)):
        p = street(rng, 3000, 50.0) + [E0, N0, 0]
        (tmp_path / name).mkdir()
        write_points(tmp_path / name / "s.laz", PointCloud.from_fields(x=p[:, 0], y=p[:, 1], z=p[:, 2]), epsg=epsg)
    strips, names, _ = collect_strips(inputs=[tmp_path])
    with pytest.raises(InputError, match="EPSG:25833.*EPSG:25832"):
        align_campaigns(strips, names, None, AlignOptions(), tmp_path)


def test_tile_transforms_apply_per_tile():
    A, B = np.eye(4), np.eye(4)
    A[:3, 3] = [0.1, 0, 0]
    B[:3, 3] = [0, 0.2, 0]
    tt = TileTransforms(10.0, (0.0, 0.0), {(0, 0): A, (1, 0): B})
    out = tt.apply(np.array([[1.0, 1, 1], [11.0, 1, 1], [25.0, 1, 1]]))
    assert np.allclose(out, [[1.1, 1, 1], [11.0, 1.2, 1], [25.0, 1, 1]])


def test_lt_align_tool_writes_transforms_and_strips(campaigns3, tmp_path, capsys):
    from tools.align import run

    root, truth, _ = campaigns3
    out = tmp_path / "out"
    rc = run(["--in", str(root), "--out", str(out), "--min-points", "300", "--write-strips", "-q"])
    assert rc == 0
    assert (out / "transforms.json").is_file() and (out / "align_report.md").is_file()
    moved = read_points(out / "c2" / "strip_0.laz")
    orig = read_points(root / "c2" / "strip_0.laz")
    assert moved.field_names == orig.field_names
    M = truth["c0"] @ np.linalg.inv(truth["c2"])
    inside = np.isin(np.floor(orig["x"] / 50), (11000, 11001))
    assert np.abs(moved.xyz - (orig.xyz @ M[:3, :3].T + M[:3, 3]))[inside].max() < 0.01
    assert np.array_equal(moved["gt_instance"], orig["gt_instance"])
    # A second run refuses to overwrite; bad input exits 2 with one line.
    assert run(["--in", str(root), "--out", str(out), "-q"]) == 2
    assert "exists" in capsys.readouterr().err
    assert run(["--in", str(tmp_path / "nope"), "--out", str(tmp_path / "o2"), "-q"]) == 2


# --- on the simulator: planted georeferencing errors G_k (truth.json) come back ------------------

def simulate(out: Path, campaigns: int, seed: int = 1, preset: str = "tiny") -> dict:
    from toolkit.simulate import get_preset, simulate_dataset

    simulate_dataset(get_preset(preset, campaigns=campaigns), seed, out)
    return json.loads((out / "truth.json").read_text())


def check_against_truth(report, dataset: Path, truth: dict, max_m: float = 0.01, max_deg: float = 0.01) -> int:
    """Every aligned tile maps the campaign's own points onto the reference frame within limits."""
    G = {c["name"]: np.asarray(c["georef"]) for c in truth["campaigns"]}
    size, origin = report.options["tile_size"], report.tile_origin
    checked = 0
    for t in report.tiles:
        if not t.aligned:
            continue
        pts = np.concatenate([read_points(p).xyz[::10] for p in sorted((dataset / t.campaign / "strips").glob("*.laz"))])
        inside = ((np.floor((pts[:, 0] - origin[0]) / size) == t.tile[0])
                  & (np.floor((pts[:, 1] - origin[1]) / size) == t.tile[1]))
        expected = np.linalg.inv(G[report.reference]) @ G[t.campaign]
        err_m, err_deg = transform_error(np.asarray(t.matrix), expected, pts[inside])
        assert err_m < max_m and err_deg < max_deg, (t.campaign, t.tile, err_m, err_deg)
        checked += 1
    return checked


@pytest.mark.slow
def test_simulator_offsets_recovered(tmp_path):
    # ~1 min on 2 busy cores; the default run checks the same on synthetic campaigns above.
    ds = tmp_path / "sim"
    truth = simulate(ds, 2)
    strips, names, _ = collect_strips(dataset=ds)
    report = align_campaigns(strips, names, None, AlignOptions(), tmp_path)
    # The planted error is decimetres: without alignment the campaigns disagree by far more than 1 cm.
    G = [np.asarray(c["georef"]) for c in truth["campaigns"]]
    centre = np.asarray(truth["street_frame"]["origin"])
    assert np.linalg.norm((np.linalg.inv(G[0]) @ G[1])[:3, :3] @ centre + (np.linalg.inv(G[0]) @ G[1])[:3, 3] - centre) > 0.02
    summary = report.summaries[1]
    assert summary.aligned >= 2, summary
    assert check_against_truth(report, ds, truth) == summary.aligned


@pytest.mark.slow
def test_simulator_five_campaigns_recovered(tmp_path):
    ds = tmp_path / "sim"
    truth = simulate(ds, 5, seed=3)
    strips, names, _ = collect_strips(dataset=ds)
    report = align_campaigns(strips, names, "campaign_02", AlignOptions(), tmp_path)
    assert all(s.aligned >= 2 for s in report.summaries)
    assert check_against_truth(report, ds, truth) >= 8


# --- the stage as a library call ----------------------------------------------------------------

def _tree_bytes(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".lt-lock"}


def test_library_run_writes_the_cli_bytes(campaigns3, tmp_path):
    import shutil

    from toolkit import align
    from tools.align import run as cli

    root, _, _ = campaigns3
    out = tmp_path / "out"
    assert cli(["--in", str(root), "--out", str(out), "--min-points", "300", "--write-strips", "-q"]) == 0
    by_cli = _tree_bytes(out)
    shutil.rmtree(out)
    report = align.run(root, out, AlignOptions(min_points=300, write_strips=True))
    assert _tree_bytes(out) == by_cli and "c2/strip_0.laz" in by_cli
    assert report.outputs["transforms"] == out / "transforms.json"
    assert json.loads(by_cli["align_report.json"])["tiles"][0]["tile"] == list(report.to_dict()["tiles"][0]["tile"])
    assert set(json.loads(by_cli["align_report.json"])) == set(report.to_dict())
    assert report.markdown() == by_cli["align_report.md"].decode()
    # Without overwrite the second call is refused before anything is written.
    from toolkit.errors import OutputExistsError
    with pytest.raises(OutputExistsError):
        align.run([root], out, AlignOptions(min_points=300))


def test_creation_date_reaches_the_aligned_strips(campaigns3, tmp_path):
    import datetime

    from toolkit import align
    from toolkit.io.las import LasSource

    root, _, _ = campaigns3
    day = datetime.date(2011, 3, 4)
    align.run([root], tmp_path, AlignOptions(min_points=300, write_strips=True), creation_date=day)
    assert LasSource(tmp_path / "c1" / "strip_0.laz").header.creation_date == day


def test_options_from_a_mapping_name_the_bad_key():
    from toolkit.options import options_from_mapping

    opt = options_from_mapping(AlignOptions, {"tile-size": 25, "grid_origin": [10, 20], "support": 5.0}, "[align]")
    assert opt.tile_size == 25.0 and opt.grid_origin == (10.0, 20.0) and opt.support == 5.0
    with pytest.raises(InputError, match=r"\[align\]: min_points.*expected int"):
        options_from_mapping(AlignOptions, {"min_points": "many"}, "[align]")
    with pytest.raises(InputError, match="grid-origin"):
        AlignOptions(grid_origin=(1.0, 2.0, 3.0))


def test_the_old_tile_origin_spelling_still_works():
    from tools.align import build_parser
    from tools._options import options_from_args

    args = build_parser().parse_args(["--in", "x", "--out", "y", "--tile-origin", "5,6"])
    assert args.tile_origin == (5.0, 6.0)
    assert "--tile-origin" not in build_parser().format_help()
    assert options_from_args(AlignOptions, build_parser().parse_args(["--out", "y", "--grid-origin", "1,2"])).grid_origin == (1.0, 2.0)
