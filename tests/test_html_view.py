"""`t2s-data show --html` (issue 20, "A 3D view"): the scene's numbers, the page in a real headless
browser (Debian's chromium), the report's 3D pages and the charts PNG with the object's surface.

The store is built by the real stages (T-SDFs, pybullet grasps, charts from contact points) on two demo
meshes; a reconstruction store holds a shrunken T-SDF of each (a distinct, real shape) and the grasp
actions it was given. The browser tests skip without /usr/bin/chromium unless T2S_REQUIRE_BROWSER=1.
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from t2s_data.cli import app
from t2s_data.datasets import DatasetConfig
from t2s_data.errors import ConfigError
from t2s_data.html_view import (
    BOX_FACES,
    HandPoser,
    HtmlViewConfig,
    _hand_config,
    object_figure,
    reconstruction_figure,
    show_html,
)
from t2s_data.preview import marching_cubes_mesh
from t2s_data.runner import ExecConfig
from t2s_data.stages.activevt import canonical_to_sim
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import TOUCH, TouchConfig, sim_to_canonical
from t2s_data.stages.touch import run as run_touch

LOCAL = ExecConfig(workers=1, progress=False)
N = 2  # procedural sphere and box
CHROMIUM = Path("/usr/bin/chromium")
runner = CliRunner()


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    from t2s_train.stages import charts as S

    root = tmp_path_factory.mktemp("html")
    demo = root / "demo.zarr"
    assert run_sdf(SdfConfig(dataset="demo", store=demo, data=DatasetConfig(limit=N)), LOCAL).ok == N
    shutil.copytree(demo, root / "sdf-only.zarr")  # the same T-SDFs, no touches
    assert run_touch(TouchConfig(store=demo, mode="grasp", patch_points=32), LOCAL).ok == N
    assert run_touch(TouchConfig(store=demo, mode="poke", pokes=4, patch_points=32), LOCAL).ok == N
    assert S.run(S.ChartsConfig(store=demo, source="points", device="cpu", threads=1), LOCAL).ok == N
    g = zarr.open_group(str(demo), mode="r")
    recons = []
    for k, acts in enumerate(([], [0, 25])):  # 0 and 2 grasps
        path = root / f"recon-{k}.zarr"
        r = zarr.open_group(str(path), mode="w")
        r.attrs.update({"t2s_schema_version": 1, "kind": "reconstruction", "gt_store": str(demo),
                        "method": "shrunk-gt", "settings": {"touches": len(acts)}})
        ids = r.create_array("ids", shape=(N,), dtype=str, chunks=(N,), fill_value="")
        ids[:] = np.asarray([str(x) for x in g["ids"][:]], dtype=object)
        a = r.create_array("sdf", data=np.asarray(g["sdf"][:]) + 0.05 * (2 - k), chunks=(1,) + g["sdf"].shape[1:])
        a.attrs.update({"grid_origin": list(g["sdf"].attrs["grid_origin"]), "voxel_size": g["sdf"].attrs["voxel_size"]})
        r.create_array("actions", data=np.asarray([acts + [-1] * (2 - len(acts))] * N, np.int32))
        recons.append(path)
    return demo, root / "sdf-only.zarr", recons


# --- the scene, numerically -------------------------------------------------------------------------

def _trace(fig, name):
    hits = [t for t in fig.data if t.name == name]
    assert len(hits) == 1, [t.name for t in fig.data]
    return hits[0]


def _xyz(t):
    return np.stack([np.asarray(t.x, np.float64), np.asarray(t.y, np.float64), np.asarray(t.z, np.float64)], 1)


def test_object_mesh_is_the_marching_cubes_of_the_stored_tsdf(stores):
    demo, _, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    fig, s = object_figure(demo, "procedural/box", grasps="none")
    v, f = marching_cubes_mesh(g["sdf"][1], g["sdf"].attrs["grid_origin"], g["sdf"].attrs["voxel_size"])
    t = _trace(fig, "object (T-SDF, level 0)")
    np.testing.assert_allclose(_xyz(t), v, atol=1e-6)  # float32 on the page
    np.testing.assert_array_equal(np.stack([t.i, t.j, t.k], 1), f)
    assert s["grasps"] == [] and s["hands"] == 0 and len(fig.data) == 1
    assert fig.layout.scene.aspectmode == "data"  # equal scaling on the three axes


def test_baked_shading_is_lambert_on_the_surface_normals(stores):
    """The object's brightness (plotly loses its own lighting on translucent meshes): on the sphere the
    area-weighted vertex normals are radial, so the shading equals Lambert's law with n = p / |p|."""
    from t2s_data.html_view import FILL_LIGHT, KEY_LIGHT

    demo, _, _ = stores
    fig, _ = object_figure(demo, "procedural/sphere", grasps="none")
    t = _trace(fig, "object (T-SDF, level 0)")
    v = _xyz(t)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    key, fill = KEY_LIGHT / np.linalg.norm(KEY_LIGHT), FILL_LIGHT / np.linalg.norm(FILL_LIGHT)
    want = np.minimum(0.42 + 0.48 * np.clip(n @ key, 0, 1) + 0.18 * np.clip(n @ fill, 0, 1), 1)
    got = np.asarray(t.intensity, np.float64)
    assert np.abs(got - want).max() < 0.03 and abs(got.max() - 0.90) < 0.01 and got.min() < 0.45
    assert t.opacity < 1 and (t.cmin, t.cmax) == (0.0, 1.0)


def test_hand_sensor_frames_patches_and_charts_equal_the_stored_poses(stores):
    demo, _, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    i = 0
    st = g["touch/grasp/status"][i]
    acts = [int(a) for a in np.flatnonzero((st == TOUCH).any(1))[[1, 12, -2]]]
    fig, s = object_figure(demo, "procedural/sphere", grasps=",".join(map(str, acts)))
    assert s["grasps"] == acts and s["hands"] == 3 and s["charts_array"] == "charts_points"
    scale = float(g["norm_scale"][i]) / float(g["sim_scale"][i])
    for a in acts:
        assert (st[a] > 0).all()
        # sensor frames: lines from the stored gel centres along the stored axes
        pos, rot = g["touch/grasp/sensor_pos"][i, a], g["touch/grasp/sensor_rot"][i, a]
        for axis, name in enumerate("xyz"):
            seg = _xyz(_trace(fig, f"action {a}: sensor {name}")).reshape(-1, 3, 3)
            np.testing.assert_allclose(seg[:, 0], pos, atol=1e-6)
            d = (seg[:, 1] - seg[:, 0]) / np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1, keepdims=True)
            np.testing.assert_allclose(d, rot[:, :, axis], atol=1e-5)
            assert np.isnan(seg[:, 2]).all()
        # the hand: 9 boxes; the palm's front face is centred on the stored hand_pos, and each sensor
        # housing's +z face (the gel) is centred on the stored sensor_pos with the stored axes
        hand = _trace(fig, f"action {a}: hand")
        hv = _xyz(hand)
        assert hv.shape == (9 * 8, 3) and len(hand.i) == 9 * 12
        np.testing.assert_allclose(hv[4:8].mean(0), g["touch/grasp/hand_pos"][i, a], atol=1e-5)  # palm +z face
        for f in range(4):
            box = hv[8 * (2 + 2 * f): 8 * (3 + 2 * f)]  # palm, then link, sensor per finger
            np.testing.assert_allclose(box[4:8].mean(0), pos[f], atol=1e-5)
            ex = (box[1] - box[0]) / np.linalg.norm(box[1] - box[0])
            ez = (box[4] - box[0]) / np.linalg.norm(box[4] - box[0])
            np.testing.assert_allclose(ex, rot[f][:, 0], atol=1e-4)
            np.testing.assert_allclose(ez, rot[f][:, 2], atol=1e-4)
            np.testing.assert_allclose(np.linalg.norm(box[4] - box[0]), 0.026 * scale, rtol=1e-4)  # housing depth
        # contact patches: the stored points of the touches, in order
        cnt, pts = g["touch/grasp/points_count"][i, a], g["touch/grasp/points"][i, a]
        want = np.concatenate([pts[f][:min(int(cnt[f]), pts.shape[1])] for f in np.flatnonzero(st[a] == TOUCH)])
        np.testing.assert_allclose(_xyz(_trace(fig, f"action {a}: contact patches")), want, atol=1e-6)
        ch = g["charts_points"][i, a]
        valid = ch[:, 0, 3] == TOUCH
        np.testing.assert_allclose(_xyz(_trace(fig, f"action {a}: charts (charts_points)")),
                                   ch[valid][..., :3].reshape(-1, 3), atol=1e-6)


def test_hand_forward_kinematics_reproduces_every_stored_sensor_pose(stores):
    """The drawn hand is the simulated one: pybullet FK from the stored hand pose and knuckle angles puts
    every posed finger's sensor link at its stored gel centre (to float32) and axes."""
    demo, _, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    fingers = ("index", "middle", "ring", "thumb")
    n = 0
    for i in range(N):
        nc, ns, sc, ss = g["norm_center"][i], float(g["norm_scale"][i]), g["sim_center"][i], float(g["sim_scale"][i])
        st, sp, sr = g["touch/grasp/status"][i], g["touch/grasp/sensor_pos"][i], g["touch/grasp/sensor_rot"][i]
        with HandPoser(_hand_config(g, "grasp")) as poser:
            for a in np.flatnonzero((st > 0).any(1)):
                poses = poser.link_poses(canonical_to_sim(g["touch/grasp/hand_pos"][i, a], nc, ns, sc, ss),
                                         g["touch/grasp/hand_rot"][i, a], g["touch/grasp/joint_angles"][i, a],
                                         np.where((st[a] > 0)[:, None, None], sr[a], 0.0))
                for f in np.flatnonzero(st[a] > 0):
                    p, r = poses[f"{fingers[f]}_sensor"]
                    assert np.linalg.norm(sim_to_canonical(p, nc, ns, sc, ss) - sp[a, f]) * ss / ns < 1e-6  # < 1 µm
                    np.testing.assert_allclose(r, sr[a, f], atol=1e-5)
                    n += 1
    assert n > 100


def test_link_boxes_are_the_urdf_visuals():
    import xml.etree.ElementTree as ET

    from t2s_data.hand import HandConfig, hand_urdf, link_boxes

    cfg = HandConfig(palm_size=(0.1, 0.08, 0.01), finger_length=0.07)
    root = ET.fromstring(hand_urdf(cfg))
    got = {}
    for link in root.iter("link"):
        vis = link.find("visual")
        got[link.get("name")] = (tuple(map(float, vis.find("geometry/box").get("size").split())),
                                 tuple(map(float, vis.find("origin").get("xyz").split())))
    want = link_boxes(cfg)
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_allclose(got[k][0], want[k][0], atol=1e-9)
        np.testing.assert_allclose(got[k][1], want[k][1], atol=1e-9)
    assert BOX_FACES.shape == (12, 3)


def test_defaults_store_without_touches_and_bad_grasps(stores):
    demo, sdf_only, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    fig, s = object_figure(demo, "procedural/box")
    touched = np.flatnonzero((g["touch/grasp/status"][1] == TOUCH).any(1))
    assert s["grasps"] == [int(touched[0]), int(touched[len(touched) // 2]), int(touched[-1])] or \
        s["grasps"] == [int(x) for x in touched[np.round(np.linspace(0, len(touched) - 1, 3)).astype(int)]]
    fig, s = object_figure(sdf_only, "procedural/box", grasps="")
    assert s["mode"] is None and len(fig.data) == 1 and fig.data[0].name == "object (T-SDF, level 0)"
    with pytest.raises(ConfigError, match="out of range"):
        object_figure(demo, "procedural/box", grasps="2,50")
    with pytest.raises(ConfigError, match="action numbers"):
        object_figure(demo, "procedural/box", grasps="two")
    res = runner.invoke(app, ["show", str(demo)])
    assert res.exit_code == 2 and "--out PREVIEW.png, --html PAGE.html or both" in res.output
    res = runner.invoke(app, ["show", str(demo), "--out", "x.png", "--grasps", "1"])
    assert res.exit_code == 2 and "add --html" in res.output
    res = runner.invoke(app, ["show", str(sdf_only), "--html", "x.html", "--mode", "grasp"])
    assert res.exit_code == 2 and "no grasp touches" in res.output


def test_pokes_have_sensor_frames_and_patches_but_no_hand(stores):
    demo, _, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    fig, s = object_figure(demo, "procedural/box", grasps="all", mode="poke")
    st = g["touch/poke/status"][1]
    assert s["mode"] == "poke" and s["grasps"] == [0, 1, 2, 3] and s["hands"] == 0 and s["charts_array"] is None
    assert not [t for t in fig.data if t.name.endswith(": hand")]
    assert s["sensor_frames"] == int((st > 0).sum())
    for p in np.flatnonzero(st[:, 0] > 0):
        seg = _xyz(_trace(fig, f"poke {p}: sensor z")).reshape(-1, 3, 3)
        np.testing.assert_allclose(seg[:, 0], g["touch/poke/sensor_pos"][1, p], atol=1e-6)
    for p in np.flatnonzero(st[:, 0] == TOUCH):
        n = min(int(g["touch/poke/points_count"][1, p, 0]), 32)
        np.testing.assert_allclose(_xyz(_trace(fig, f"poke {p}: contact patches")), g["touch/poke/points"][1, p, 0, :n],
                                   atol=1e-6)
    assert (st == TOUCH).any()  # the box is poked somewhere


def test_reconstruction_figure_prediction_beside_ground_truth(stores):
    demo, _, recons = stores
    g = zarr.open_group(str(demo), mode="r")
    fig, s = reconstruction_figure(demo, "procedural/sphere", [("0 grasps", recons[0]), ("2 grasps", recons[1])])
    gt_v, _ = marching_cubes_mesh(g["sdf"][0], g["sdf"].attrs["grid_origin"], g["sdf"].attrs["voxel_size"])
    gt = _trace(fig, "ground truth (T-SDF, level 0)")
    np.testing.assert_allclose(_xyz(gt), gt_v, atol=1e-6)
    assert gt.scene == "scene"
    for k, label in enumerate(("0 grasps", "2 grasps")):
        r = zarr.open_group(str(recons[k]), mode="r")
        pv, _ = marching_cubes_mesh(r["sdf"][0], r["sdf"].attrs["grid_origin"], r["sdf"].attrs["voxel_size"])
        t = _trace(fig, f"{label}: prediction")
        assert t.scene == "scene2"
        np.testing.assert_allclose(_xyz(t), pv, atol=1e-6)
    # the shrunken spheres: radius smaller than the ground truth's by the offset (0.1, then 0.05)
    r_gt = np.linalg.norm(gt_v, axis=1).mean()
    for k, off in enumerate((0.10, 0.05)):
        r = np.linalg.norm(_xyz(_trace(fig, f"{('0 grasps', '2 grasps')[k]}: prediction")), axis=1).mean()
        assert abs((r_gt - r) - off) < 0.01
    # the 2-grasp store was given actions 0 and 25: their ground-truth patches, in both scenes
    st, pts, cnt = g["touch/grasp/status"][0], g["touch/grasp/points"][0], g["touch/grasp/points_count"][0]
    want = np.concatenate([pts[a, f][:min(int(cnt[a, f]), pts.shape[2])] for a in (0, 25)
                           for f in np.flatnonzero(st[a] == TOUCH)])
    given = [t for t in fig.data if t.name == "2 grasps: contact patches given"]
    assert sorted(t.scene for t in given) == ["scene", "scene2"]
    np.testing.assert_allclose(_xyz(given[0]), want, atol=1e-6)
    assert not [t for t in fig.data if t.name == "0 grasps: contact patches given"]
    assert s["predictions"][1]["contact_points"] == len(want)
    buttons = fig.layout.updatemenus[0].buttons
    assert [b.label for b in buttons] == ["0 grasps", "2 grasps"]
    assert buttons[0].args[0]["visible"] == [True, True, False, False, False]


# --- the page in a headless browser --------------------------------------------------------------------

def _browser():
    if not CHROMIUM.exists():
        if os.environ.get("T2S_REQUIRE_BROWSER") == "1":
            pytest.fail(f"{CHROMIUM} is missing and T2S_REQUIRE_BROWSER=1 (apt-get install chromium)")
        pytest.skip(f"no headless browser: {CHROMIUM} is missing (apt-get install chromium; "
                    "T2S_REQUIRE_BROWSER=1 makes this a failure)")
    return str(CHROMIUM)


def _chromium(page: Path, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """One headless chromium run on the page: software WebGL, every proxy pointing nowhere."""
    cmd = [_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--proxy-server=127.0.0.1:9",
           f"--user-data-dir={tmp_path / 'chromium-profile'}", "--virtual-time-budget=15000",
           "--window-size=1200,850", "--hide-scrollbars", *args, page.absolute().as_uri()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


def _body_attrs(dom: str) -> dict[str, str]:
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    return {k: html.unescape(v) for k, v in re.findall(r'(data-t2s-[a-z-]+)="([^"]*)"', body.group(1))}


def test_page_renders_the_scene_in_chromium_offline(stores, tmp_path):
    demo, _, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    st, ch = g["touch/grasp/status"][1], g["charts_points"][1]
    acts = [int(a) for a in np.flatnonzero((st == TOUCH).any(1))[[0, 6, -1]]]
    page = tmp_path / "box.html"
    res = runner.invoke(app, ["show", str(demo), "--id", "procedural/box", "--html", str(page), "--grasps",
                              ",".join(map(str, acts))])
    assert res.exit_code == 0, res.output
    assert "3 hands" in res.output and page.is_file()
    text = page.read_text()
    # self-contained: no script, style sheet or image from elsewhere (plotly.js is inline)
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=[\"']?(https?:)?//", text, re.IGNORECASE)
    assert "Content-Security-Policy" in text and "default-src 'none'" in text
    _, s = object_figure(demo, "procedural/box", grasps=",".join(map(str, acts)))
    # the object; per action its hand, 3 sensor axes, patches and charts (touched actions: both exist)
    assert s["traces"] == 1 + sum(1 + 3 + 1 + int((ch[a, :, 0, 3] == TOUCH).any()) for a in acts)
    run = _chromium(page, tmp_path, "--dump-dom")
    assert run.returncode == 0, run.stderr[-2000:]
    attrs = _body_attrs(run.stdout)
    assert attrs.get("data-t2s-ready") == "1", (attrs, run.stderr[-2000:])
    assert int(attrs["data-t2s-traces"]) == s["traces"]
    assert attrs["data-t2s-scenes"] == "1" and attrs["data-t2s-webgl-scenes"] == "1"  # WebGL scene drawn
    assert int(attrs["data-t2s-canvases"]) >= 1
    assert json.loads(attrs["data-t2s-resources"]) == []  # the page fetched nothing
    assert "data-t2s-blocked" not in re.search(r"<html[^>]*>", run.stdout).group(0)
    assert "WebGL is not supported" not in run.stdout.split("<script", 1)[0]


def test_page_pixels_show_the_object(stores, tmp_path):
    """A screenshot: the object's colour (shaded) covers a large part of the plot, not a blank page."""
    from PIL import Image

    _, sdf_only, _ = stores
    page = tmp_path / "sphere.html"
    show_html(HtmlViewConfig(store=sdf_only, out=page, object_id="procedural/sphere"))
    shot = tmp_path / "shot.png"
    run = _chromium(page, tmp_path, f"--screenshot={shot}")
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"), np.int32)
    # the mesh: bluish grey (b > r, not background white / the scene's light grey), any shade
    r, gch, b = img[..., 0], img[..., 1], img[..., 2]
    mesh = (b - r >= 6) & (b < 235) & (np.abs(gch - (r + b) / 2) < 25)
    share = mesh.mean()
    assert share > 0.05, share  # a 1.8-wide sphere in a 1200 x 850 window
    ys, xs = np.nonzero(mesh)
    assert 300 < xs.mean() < 900 and 200 < ys.mean() < 700  # drawn in the middle of the scene


def test_reconstruction_page_via_show_and_report_pages(stores, tmp_path):
    from t2s_train.report import CurvePoint, write_3d_pages

    demo, _, recons = stores
    page = tmp_path / "recon.html"
    res = runner.invoke(app, ["show", str(recons[1]), "--id", "procedural/box", "--html", str(page)])
    assert res.exit_code == 0, res.output
    assert "1 prediction(s) beside the ground truth" in res.output
    pts = [CurvePoint(k, N, 0, 1.0, 1.0, "u", r) for k, r in zip((0, 2), recons)]
    pages = write_3d_pages(demo, pts, ["procedural/sphere", "procedural/box"], tmp_path / "3d", "recon-")
    assert [p.name for p in pages] == ["recon-procedural_sphere.html", "recon-procedural_box.html"]
    js = tmp_path / "3d" / "plotly.min.js"
    assert js.is_file() and js.stat().st_size > 1_000_000  # one plotly.js for the folder's pages
    assert pages[0].stat().st_size < js.stat().st_size
    assert re.search(r'<script[^>]*src="plotly.min.js"', pages[0].read_text())
    assert "Content-Security-Policy" in page.read_text() and not re.search(r"<script[^>]*src=", page.read_text())
    # the report's page (plotly.min.js beside it) in the browser: both scenes drawn, nothing from elsewhere
    run = _chromium(pages[1], tmp_path, "--dump-dom")
    attrs = _body_attrs(run.stdout)
    assert attrs.get("data-t2s-ready") == "1", (attrs, run.stderr[-2000:])
    assert attrs["data-t2s-scenes"] == "2" and attrs["data-t2s-webgl-scenes"] == "2"
    _, s = reconstruction_figure(demo, "procedural/box", [(f"{p.grasps} grasps", p.pred) for p in pts])
    assert int(attrs["data-t2s-traces"]) == s["traces"] == 1 + 1 + 3  # GT; 0 grasps; 2 grasps + its patches x 2
    loaded = json.loads(attrs["data-t2s-resources"])
    # (ready = plotly.min.js ran; chromium lists no resource timing for file:// scripts, so at most that one)
    assert all(u.startswith("file://") and u.endswith("/3d/plotly.min.js") for u in loaded), loaded
    assert "data-t2s-blocked" not in re.search(r"<html[^>]*>", run.stdout).group(0)
    # show on a reconstruction store refuses --grasps (it has no touches of its own)
    res = runner.invoke(app, ["show", str(recons[1]), "--html", str(page), "--grasps", "1"])
    assert res.exit_code == 2 and "reconstruction store" in res.output


def test_charts_png_has_equal_axes_and_the_surface(stores, tmp_path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from t2s_data.show import charts_axes, charts_figure

    demo, _, _ = stores
    g = zarr.open_group(str(demo), mode="r")
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = charts_axes(fig, demo, "procedural/box", "charts_points")
    fig.canvas.draw()  # mplot3d projects its polygons when drawn
    lims = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
    np.testing.assert_allclose(lims - lims[0], 0, atol=1e-12)  # the same range on x, y and z
    np.testing.assert_allclose(ax.get_box_aspect() / ax.get_box_aspect()[0], 1, atol=1e-12)
    _, f = marching_cubes_mesh(g["sdf"][1], g["sdf"].attrs["grid_origin"], g["sdf"].attrs["voxel_size"])
    surf = [c for c in ax.collections if isinstance(c, Poly3DCollection) and len(c.get_paths()) == len(f)]
    assert len(surf) == 1 and surf[0].get_alpha() < 0.5  # the object's surface, translucent
    n_charts = int((g["charts_points"][1][..., 0, 3] == TOUCH).sum())
    assert len([c for c in ax.collections if isinstance(c, Poly3DCollection)]) == 1 + n_charts
    out = charts_figure(demo, "procedural/box", tmp_path / "charts.png", array="charts_points")
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB"), np.int32)
    assert img.shape == (700, 700, 3)
    orange = (img[..., 0] > 180) & (img[..., 1] > 80) & (img[..., 1] < 190) & (img[..., 2] < 130)
    assert orange.sum() > 500  # the charts are drawn over the surface


def test_the_page_policy_blocks_a_fetch(tmp_path):
    """Control for the offline checks above: with the page's policy, a request elsewhere is blocked and
    recorded (so an empty record means nothing was requested)."""
    from t2s_data.html_view import CSP, VIOLATION_JS

    page = tmp_path / "control.html"
    page.write_text(f'<!doctype html><html><head><meta http-equiv="Content-Security-Policy" content="{CSP}">'
                    f'{VIOLATION_JS}</head><body><img src="http://example.invalid/x.png"></body></html>')
    run = _chromium(page, tmp_path, "--dump-dom")
    assert 'data-t2s-blocked="http://example.invalid/x.png"' in run.stdout, run.stdout[:1000]


def test_report_links_a_3d_page_per_gallery_object(stores, tmp_path):
    """The report step end to end: real `t2s-eval --metric cd` folders of the two reconstruction stores,
    then index.md links one page per gallery object, each beside one shared plotly.min.js."""
    from t2s_train.eval_cli import app as eval_app
    from t2s_train.report import ReportConfig, write_report

    demo, _, recons = stores
    dirs = []
    for k, r in enumerate(recons):
        d = tmp_path / f"eval-{k}"
        res = runner.invoke(eval_app, ["--metric", "cd", "--pred", str(r), "--gt", str(demo), "--points", "1000",
                                       "--draws", "1", "--out", str(d)])
        assert res.exit_code == 0, res.output
        dirs.append(d)
    out = tmp_path / "report"
    index = write_report(ReportConfig(store=demo, out=out, curve=tuple(dirs), previews=0, gallery=2))
    text = index.read_text()
    links = re.findall(r"\[([^\]]+)\]\((3d/[^)]+\.html)\)", text)
    assert links == [("procedural/sphere", "3d/recon-procedural_sphere.html"),
                     ("procedural/box", "3d/recon-procedural_box.html")], text
    for _, rel in links:
        page = (out / rel).read_text()
        assert "Content-Security-Policy" in page and re.search(r'<script[^>]*src="plotly.min.js"', page)
        for name in ("ground truth (T-SDF, level 0)", "0 grasps: prediction", "2 grasps: prediction"):
            assert page.count(f'"name":"{name}"') == 1, name
    assert sorted(p.name for p in (out / "3d").iterdir()) == ["plotly.min.js", "recon-procedural_box.html",
                                                              "recon-procedural_sphere.html"]
