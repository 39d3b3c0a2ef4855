"""`t2s-data show --html`: an offline 3D page of one object (plotly: rotate, zoom, legend toggles).

Everything is drawn in the object's **canonical frame** (docs/conventions.md, the T-SDF's frame):

- the object: the marching-cubes mesh of its stored T-SDF at level 0 (``preview.marching_cubes_mesh``),
  translucent, with baked shading (``baked_shading``);
- the hand at the chosen grasps: the boxes of ``hand.hand_urdf`` (``hand.link_boxes``) placed by pybullet
  forward kinematics in the simulator frame from the stored `touch/grasp/hand_pos` (moved back to the
  simulator frame with ``canonical_to_sim``), `hand_rot` and `joint_angles`, each distal joint at the
  angle that gives the stored `sensor_rot` (π/2 − knuckle, its target, for a finger without a pose),
  then moved to the canonical frame with ``sim_to_canonical``: every gel face lies on its `sensor_pos`;
- the sensor frames: the stored `sensor_pos` / `sensor_rot` (x red, y green, z blue: out of the gel);
- the contact patches: `touch/<mode>/points` (the first `points_count` of each touch);
- the charts of the chosen touches, when the store has a charts array (`charts`, else `charts_gt`, else
  `charts_points`; `charts_poke*` for pokes), as triangles (``charts.faces``).

A reconstruction store gets the prediction beside its ground truth (both canonical; cameras linked),
and the ground-truth contact patches of the grasps it was given. The page is one HTML file with
plotly.js inline (``plotlyjs="inline"``) or beside it (``"directory"``: one ``plotly.min.js`` shared by
the pages of a folder, as the report does). Its Content-Security-Policy forbids every fetch from
elsewhere, so it works offline and cannot call out; after plotting it marks ``<body>`` with
``data-t2s-*`` attributes (traces, scenes with a WebGL plot, the resources it loaded) for tests.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError, StoreError
from .runfolder import write_text_atomic
from .store import OK, StoreLocation, find_object, is_reconstruction, open_store, reconstruction_status

log = logging.getLogger(__name__)

DEFAULT_GRASPS = 3
"""Without --grasps: this many of the actions (or pokes) with a touch, spread evenly over their indices."""
AXIS_LENGTH_M = 0.012
"""Sensor-frame arrows, simulator metres (drawn in canonical units: × norm_scale / sim_scale)."""
OBJECT_COLOR = "#c5cedb"
GT_COLOR = "#b8b8b8"
PRED_COLOR = "#8fa9e0"
CHART_COLOR = "#f08a3c"
AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")
HAND_COLORS = {"palm": "#8c8c99", "link": "#4d4d59", "sensor": "#2a8cd9"}
PATCH_COLORS = ("#e377c2", "#17becf", "#bcbd22", "#9467bd", "#8c564b", "#ff7f0e", "#7f7f7f", "#d62728")

CSP = ("default-src 'none'; script-src 'self' file: 'unsafe-inline' 'unsafe-eval'; style-src 'unsafe-inline'; "
       "img-src data: blob:; font-src data:; connect-src 'none'")
"""The page's Content-Security-Policy: inline code and data: URLs only (plus plotly.min.js beside the page in
"directory" mode); no fetch, image, font or script from anywhere else."""

MARK_JS = """
var gd = document.getElementById('{plot_id}');
var t2sScenes = Object.keys(gd._fullLayout).filter(function (k) { return /^scene[0-9]*$/.test(k); });
function t2sMark() {
  var b = document.body;
  var gl = t2sScenes.filter(function (k) { var s = gd._fullLayout[k]._scene; return !!(s && s.glplot); });
  b.setAttribute('data-t2s-traces', String(gd.data.length));
  b.setAttribute('data-t2s-scenes', String(t2sScenes.length));
  b.setAttribute('data-t2s-webgl-scenes', String(gl.length));
  b.setAttribute('data-t2s-canvases', String(gd.querySelectorAll('.gl-container canvas').length));
  b.setAttribute('data-t2s-resources',
                 JSON.stringify(performance.getEntriesByType('resource').map(function (e) { return e.name; })));
  b.setAttribute('data-t2s-ready', '1');
}
t2sMark();
var t2sSyncing = false;
gd.on('plotly_relayout', function (ev) {
  if (t2sSyncing || t2sScenes.length < 2) return;
  var src = null, cam = null;
  Object.keys(ev).forEach(function (k) {
    var m = k.match(/^(scene[0-9]*)\\.camera$/);
    if (m) { src = m[1]; cam = ev[k]; }
  });
  if (!cam) return;
  var upd = {};
  t2sScenes.forEach(function (s) { if (s !== src) upd[s + '.camera'] = cam; });
  t2sSyncing = true;
  Plotly.relayout(gd, upd).then(function () { t2sSyncing = false; }, function () { t2sSyncing = false; });
});
"""
VIOLATION_JS = ("<script>document.addEventListener('securitypolicyviolation', function (e) {"
                "var h = document.documentElement; h.setAttribute('data-t2s-blocked', "
                "((h.getAttribute('data-t2s-blocked') || '') + ' ' + e.blockedURI).trim()); });</script>")


@dataclass(frozen=True)
class HtmlViewConfig:
    store: StoreLocation
    out: Path
    object_id: str | None = None  # default: the first object with a T-SDF
    grasps: str = ""  # "" = DEFAULT_GRASPS touched actions (spread), "all", "none", or "0,3,7"
    mode: str | None = None  # grasp or poke (default: what the store has, grasp first)
    plotlyjs: str = "inline"  # or "directory"

    def validate(self) -> None:
        if self.plotlyjs not in ("inline", "directory"):
            raise ConfigError(f"plotlyjs must be inline or directory, got {self.plotlyjs!r}")


# --- geometry ---------------------------------------------------------------------------------------

_BOX_QUADS = ((0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5))
BOX_FACES = np.array([t for a, b, c, d in _BOX_QUADS for t in ((a, b, c), (a, c, d))], np.int64)
"""12 triangles of a box whose corner i has signs (bit 0: x, bit 1: y, bit 2: z), oriented outward."""
_SIGNS = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], np.float64) * 2 - 1


def box_corners(size, centre, pos, rot) -> np.ndarray:
    """(8, 3) corners of a box (``size``, ``centre`` in its link frame) for the link pose (pos, rot columns)."""
    local = np.asarray(centre, np.float64) + _SIGNS * (np.asarray(size, np.float64) / 2)
    return np.asarray(pos, np.float64) + local @ np.asarray(rot, np.float64).T


class HandPoser:
    """pybullet forward kinematics of the generated hand (DIRECT client, no object, nothing simulated)."""

    def __init__(self, cfg):
        from .hand import FINGERS, hand_urdf
        from .sim import import_pybullet

        pb = self.pb = import_pybullet()
        self.cfg = cfg
        self.cid = pb.connect(pb.DIRECT)
        with tempfile.TemporaryDirectory(prefix="t2s-hand-") as d:
            path = Path(d) / "t2s_hand.urdf"
            path.write_text(hand_urdf(cfg))
            self.body = pb.loadURDF(str(path), useFixedBase=True, physicsClientId=self.cid)
        self.links = {"palm": -1}
        for j in range(pb.getNumJoints(self.body, physicsClientId=self.cid)):
            info = pb.getJointInfo(self.body, j, physicsClientId=self.cid)
            self.links[info[12].decode()] = j  # a link's index = its parent joint's
        self.knuckles = [self.links[f"{f}_link"] for f in FINGERS]
        self.distals = [self.links[f"{f}_sensor"] for f in FINGERS]

    def link_poses(self, position, rotation, knuckle_angles,
                   sensor_rot=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{link: (position, rotation columns)} in the frame of ``position`` (simulator metres).

        Distal joints at π/2 − knuckle (what the grasp drives them to); where ``sensor_rot`` (4, 3, 3) is
        given and non-zero (a posed finger) the distal angle is the one that gives that stored sensor
        rotation (the distal joint turns about the sensor's x axis; under load it lags its target)."""
        from scipy.spatial.transform import Rotation

        pb, cid = self.pb, self.cid
        q = Rotation.from_matrix(np.asarray(rotation, np.float64)).as_quat()
        pb.resetBasePositionAndOrientation(self.body, list(map(float, position)), list(map(float, q)),
                                           physicsClientId=cid)
        distal = [float(self.cfg.q_open - a) for a in knuckle_angles]
        for k, d, a, b in zip(self.knuckles, self.distals, knuckle_angles, distal):
            pb.resetJointState(self.body, k, float(a), 0.0, physicsClientId=cid)
            pb.resetJointState(self.body, d, b, 0.0, physicsClientId=cid)
        if sensor_rot is not None:
            for n, d in enumerate(self.distals):
                want = np.asarray(sensor_rot[n], np.float64)
                if not np.abs(want).sum() > 0:
                    continue
                st = pb.getLinkState(self.body, d, computeForwardKinematics=True, physicsClientId=cid)
                delta = np.asarray(pb.getMatrixFromQuaternion(st[5]), np.float64).reshape(3, 3).T @ want
                pb.resetJointState(self.body, d, distal[n] + float(np.arctan2(delta[2, 1], delta[1, 1])), 0.0,
                                   physicsClientId=cid)
        out = {"palm": (np.asarray(position, np.float64), np.asarray(rotation, np.float64))}
        for name, link in self.links.items():
            if link < 0:
                continue
            st = pb.getLinkState(self.body, link, computeForwardKinematics=True, physicsClientId=cid)
            out[name] = (np.asarray(st[4], np.float64),
                         np.asarray(pb.getMatrixFromQuaternion(st[5]), np.float64).reshape(3, 3))
        return out

    def mesh(self, position, rotation, knuckle_angles, sensor_rot=None) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """The hand's boxes as one triangle mesh (simulator frame): vertices, faces, each face's link kind."""
        from .hand import link_boxes

        poses = self.link_poses(position, rotation, knuckle_angles, sensor_rot)
        V, F, kinds = [], [], []
        for n, (name, (size, centre)) in enumerate(link_boxes(self.cfg).items()):
            p, r = poses[name]
            V.append(box_corners(size, centre, p, r))
            F.append(BOX_FACES + 8 * n)
            kinds += [name.rsplit("_", 1)[-1] if "_" in name else "palm"] * len(BOX_FACES)
        return np.concatenate(V), np.concatenate(F), kinds

    def close(self) -> None:
        if self.cid >= 0:
            self.pb.disconnect(physicsClientId=self.cid)
            self.cid = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _hand_config(g, mode: str):
    from .hand import HandConfig

    cfg = dict(g.attrs.get("stages", {}).get(f"touch-{mode}", {}).get("config", {}).get("hand", {}))
    known = HandConfig.__dataclass_fields__
    return HandConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items() if k in known})


# --- traces -----------------------------------------------------------------------------------------

def _mesh3d(v, f, name, color=None, opacity=1.0, facecolor=None, **kw):
    import plotly.graph_objects as go

    v = np.asarray(v, np.float32)
    f = np.asarray(f, np.uint16 if len(v) <= np.iinfo(np.uint16).max else np.uint32)  # a third smaller page
    args = dict(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], name=name, opacity=opacity,
                flatshading=True, showlegend=True, hoverinfo="name",
                lighting=dict(ambient=0.5, diffuse=0.65, specular=0.1, roughness=0.8),
                lightposition=dict(x=5e4, y=2.5e4, z=1e5))  # from above (plotly's default light lies in z = 0)
    if facecolor is not None:
        args["facecolor"] = facecolor
    else:
        args["color"] = color
    return go.Mesh3d(**args, **kw)


KEY_LIGHT = np.array([0.4, -0.5, 0.77])
FILL_LIGHT = np.array([-0.6, 0.7, -0.39])


def baked_shading(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per-vertex brightness (n,) in [0.42, 1] under a key and a fill light fixed in the canonical frame
    (Lambert on area-weighted vertex normals). plotly's own lighting is lost on translucent meshes, which
    then render flat; baked shading keeps the shape readable at any opacity."""
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted, outward
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    key, fill = (x / np.linalg.norm(x) for x in (KEY_LIGHT, FILL_LIGHT))
    return np.minimum(0.42 + 0.48 * np.clip(vn @ key, 0, 1) + 0.18 * np.clip(vn @ fill, 0, 1), 1.0)


def _shaded_mesh(v, f, name, color, opacity=1.0, **kw):
    """A marching-cubes surface with baked shading (``baked_shading``), smooth."""
    import plotly.graph_objects as go

    v32 = np.asarray(v, np.float32)
    f = np.asarray(f, np.uint16 if len(v32) <= np.iinfo(np.uint16).max else np.uint32)
    return go.Mesh3d(x=v32[:, 0], y=v32[:, 1], z=v32[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], name=name,
                     opacity=opacity, intensity=baked_shading(v, f).astype(np.float32), intensitymode="vertex",
                     colorscale=[[0.0, "rgb(0,0,0)"], [1.0, color]], cmin=0.0, cmax=1.0, showscale=False,
                     flatshading=False,
                     lighting=dict(ambient=1.0, diffuse=0.0, specular=0.0, fresnel=0.0), showlegend=True,
                     hoverinfo="name", **kw)


def _points(p, name, color, size=2.5, **kw):
    import plotly.graph_objects as go

    p = np.asarray(p, np.float32).reshape(-1, 3)
    return go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=name,
                        marker=dict(size=size, color=color), hoverinfo="name", **kw)


def _segments(starts, ends, name, color, **kw):
    import plotly.graph_objects as go

    xyz = np.full((len(starts) * 3, 3), np.nan, np.float64)
    xyz[0::3], xyz[1::3] = starts, ends
    return go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="lines", name=name, connectgaps=False,
                        line=dict(color=color, width=5), hoverinfo="name", **kw)


def _scene(cube: tuple[float, float] | None = None):
    """Equal scaling on x, y, z: the data's own extent, or the same range ``cube`` on every axis (scenes
    shown side by side then look at the same box)."""
    ax = dict(showbackground=True, backgroundcolor="#f4f5f7", gridcolor="#dde", zerolinecolor="#bbc")
    if cube is not None:
        ax["range"] = list(cube)
    return dict(aspectmode="data" if cube is None else "cube", xaxis=dict(title="x", **ax), yaxis=dict(title="y", **ax),
                zaxis=dict(title="z", **ax))


# --- one data-store object -----------------------------------------------------------------------------

def touch_status_name(g, mode: str) -> str | None:
    """The stage-status array of a store's ``touch/<mode>``: `status/touch-<mode>` (render-touch) or
    `status/import-activevt` (imported grasps); None when neither exists."""
    for name in (f"status/touch-{mode}", "status/import-activevt" if mode == "grasp" else None):
        if name and name in g and f"touch/{mode}/status" in g:
            return name
    return None


def _touch_mode(g, mode: str | None) -> str | None:
    from .stages.touch import MODES

    have = [m for m in MODES if touch_status_name(g, m)]
    if mode is not None:
        if mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
        if mode not in have:
            raise StoreError(f"the store has no {mode} touches (has: {', '.join(have) or 'none'})")
        return mode
    return have[0] if have else None


def parse_grasps(text: str, status: np.ndarray) -> list[int]:
    """Actions (or pokes) to draw: "" = DEFAULT_GRASPS of those with a touch (spread), "all", "none", "0,3,7"."""
    from .stages.touch import TOUCH

    n = len(status)
    text = (text or "").strip().lower()
    if text == "":  # spread over the sphere: the first, the last and evenly between (rings run pole to pole)
        touched = np.flatnonzero((status == TOUCH).any(axis=1))
        if len(touched) <= DEFAULT_GRASPS:
            return [int(a) for a in touched]
        picks = np.unique(np.round(np.linspace(0, len(touched) - 1, DEFAULT_GRASPS)).astype(int))
        return [int(touched[k]) for k in picks]
    if text == "all":
        return list(range(n))
    if text == "none":
        return []
    try:
        chosen = [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise ConfigError(f"--grasps {text!r}: give action numbers such as 0,3,7, or all / none") from None
    bad = [a for a in chosen if not 0 <= a < n]
    if bad:
        raise ConfigError(f"--grasps {', '.join(map(str, bad))}: out of range (the object has actions 0…{n - 1})")
    return list(dict.fromkeys(chosen))


def _charts_array(g, mode: str) -> str | None:
    base = "charts" if mode == "grasp" else "charts_poke"
    return next((a for a in (base, f"{base}_gt", f"{base}_points") if a in g), None)


def object_figure(store: StoreLocation, object_id: str | None = None, grasps: str = "", mode: str | None = None):
    """The plotly figure of one data-store object (canonical frame) and a summary dict of what it shows."""
    import plotly.graph_objects as go

    from .integrity import read_object
    from .preview import marching_cubes_mesh
    from .show import grid_of, object_with_sdf
    from .stages.activevt import canonical_to_sim
    from .stages.touch import TOUCH, sim_to_canonical

    g = open_store(store, "r")
    index, oid = object_with_sdf(g, store, object_id)
    sdf = np.asarray(read_object(g, "sdf", index), np.float32)
    origin, voxel = grid_of(g["sdf"])
    traces, summary = [], {"id": oid, "index": index, "frame": "canonical", "mode": None, "grasps": [],
                           "hands": 0, "sensor_frames": 0, "patch_points": 0, "charts": 0, "charts_array": None}
    try:
        v, f = marching_cubes_mesh(sdf, origin, voxel)
        traces.append(_shaded_mesh(v, f, "object (T-SDF, level 0)", OBJECT_COLOR, opacity=0.6))
        summary["object_faces"] = int(len(f))
    except ValueError as exc:
        log.warning("%s: %s", oid, exc)
        summary["object_faces"] = 0
    mode = _touch_mode(g, mode)
    notes = []
    if mode is not None and g[touch_status_name(g, mode)][index] == OK:
        base = f"touch/{mode}"
        for name in ("status", "points", "points_count", "sensor_pos", "sensor_rot"):
            read_object(g, f"{base}/{name}", index)  # a clear error for a missing or damaged chunk
        st = np.asarray(g[f"{base}/status"][index])
        chosen = parse_grasps(grasps, st)
        pts, cnt = np.asarray(g[f"{base}/points"][index]), np.asarray(g[f"{base}/points_count"][index])
        spos = np.asarray(g[f"{base}/sensor_pos"][index], np.float64)
        srot = np.asarray(g[f"{base}/sensor_rot"][index], np.float64)
        nc, ns = np.asarray(g["norm_center"][index], np.float64), float(g["norm_scale"][index])
        sc, ss = np.asarray(g["sim_center"][index], np.float64), float(g["sim_scale"][index])
        scale = ns / ss  # canonical units per simulator metre
        has_hand = mode == "grasp" and f"{base}/hand_pos" in g
        charts_name = _charts_array(g, mode)
        charts = np.asarray(g[charts_name][index]) if charts_name else None
        if charts_name:
            from .charts import faces as chart_faces

            cf = chart_faces()
        summary.update(mode=mode, grasps=chosen, charts_array=charts_name)
        word = "action" if mode == "grasp" else "poke"
        poser = HandPoser(_hand_config(g, mode)) if has_hand and chosen else None
        try:
            for n, a in enumerate(chosen):
                group = f"{word} {a}"
                colour = PATCH_COLORS[n % len(PATCH_COLORS)]
                kw = dict(legendgroup=group, legendgrouptitle_text=group)
                posed = st[a] > 0
                if not posed.any():
                    notes.append(f"{group}: no intersection")
                    continue
                if poser is not None:
                    hp = np.asarray(g[f"{base}/hand_pos"][index, a], np.float64)
                    hr = np.asarray(g[f"{base}/hand_rot"][index, a], np.float64)
                    q = np.asarray(g[f"{base}/joint_angles"][index, a], np.float64)
                    hv, hf, kinds = poser.mesh(canonical_to_sim(hp, nc, ns, sc, ss), hr, q,
                                                np.where(posed[:, None, None], srot[a], 0.0))
                    traces.append(_mesh3d(sim_to_canonical(hv, nc, ns, sc, ss), hf, f"{group}: hand",
                                          facecolor=[HAND_COLORS[k] for k in kinds], **kw))
                    summary["hands"] += 1
                p0 = spos[a][posed]
                for axis, (c, label) in enumerate(zip(AXIS_COLORS, "xyz")):
                    length = AXIS_LENGTH_M * scale * (1.5 if axis == 2 else 1.0)
                    traces.append(_segments(p0, p0 + length * srot[a][posed][:, :, axis], f"{group}: sensor {label}",
                                            c, showlegend=axis == 2, **kw))
                summary["sensor_frames"] += int(posed.sum())
                touched = np.flatnonzero(st[a] == TOUCH)
                if len(touched):
                    patch = np.concatenate([pts[a, f][: max(0, min(int(cnt[a, f]), pts.shape[2]))] for f in touched])
                    traces.append(_points(patch, f"{group}: contact patches", colour, **kw))
                    summary["patch_points"] += int(len(patch))
                if charts is not None:
                    valid = np.flatnonzero(charts[a, :, 0, 3] == TOUCH)
                    if len(valid):
                        cv = charts[a, valid, :, :3].reshape(-1, 3)
                        ff = np.concatenate([cf + k * charts.shape[2] for k in range(len(valid))])
                        traces.append(_mesh3d(cv, ff, f"{group}: charts ({charts_name})", CHART_COLOR, **kw))
                        summary["charts"] += int(len(valid))
        finally:
            if poser is not None:
                poser.close()
    elif mode is not None:
        notes.append(f"no {mode} touches for this object")
    shown = f"; {word}s {', '.join(map(str, summary['grasps']))}" if summary["grasps"] else ""
    title = f"{oid} (canonical frame{', ' + mode if mode else ''}{shown})"
    if notes:
        title += "<br><sub>" + "; ".join(notes) + "</sub>"
    fig = go.Figure(traces)
    fig.update_layout(title=dict(text=_esc(title)), scene=_scene(), legend=dict(groupclick="togglegroup"),
                      margin=dict(l=0, r=0, t=60, b=0), height=800)
    summary["traces"] = len(traces)
    return fig, summary


def _esc(text: str) -> str:
    """Escape an id for plotly's HTML-ish text (keeping the <br> / <sub> markup added here)."""
    import html

    keep = {"<br>": "\0br", "<sub>": "\0s", "</sub>": "\0/s"}
    for k, v in keep.items():
        text = text.replace(k, v)
    text = html.escape(text, quote=False)
    for k, v in keep.items():
        text = text.replace(v, k)
    return text


# --- reconstructions ---------------------------------------------------------------------------------

def _gt_touches(gt, gi: int):
    """(status, points, points_count) of GT object ``gi``'s grasps, or None when it has none."""
    status = touch_status_name(gt, "grasp")
    if status is None or "touch/grasp/points" not in gt or gt[status][gi] != OK:
        return None
    return tuple(np.asarray(gt[f"touch/grasp/{k}"][gi]) for k in ("status", "points", "points_count"))


def _gt_contacts(touches, actions) -> np.ndarray | None:
    """The ground-truth contact patches (canonical) of the given grasp actions (``_gt_touches``)."""
    from .stages.touch import TOUCH

    acts = [int(a) for a in np.asarray(actions).ravel() if a >= 0]
    if touches is None or not acts:
        return None
    st, pts, cnt = touches
    out = [pts[a, f][: max(0, min(int(cnt[a, f]), pts.shape[2]))] for a in acts if a < len(st)
           for f in np.flatnonzero(st[a] == TOUCH)]
    return np.concatenate(out) if out else None


def reconstruction_figure(gt_store: StoreLocation | None, object_id: str, preds: list[tuple[str, StoreLocation]]):
    """Ground truth (left) beside the prediction (right) of ``object_id``; with several predictions
    (e.g. after 0…5 grasps) buttons choose the one shown. Both scenes canonical, cameras linked."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from .integrity import read_object
    from .preview import marching_cubes_mesh
    from .show import grid_of

    gt = gi = None
    gt_mesh = None
    if gt_store is not None:
        try:
            gt = open_store(gt_store, "r")
            gi = find_object(gt, object_id)
            if "status/sdf" not in gt or gt["status/sdf"][gi] == OK:
                gt_mesh = marching_cubes_mesh(np.asarray(read_object(gt, "sdf", gi), np.float32), *grid_of(gt["sdf"]))
        except (StoreError, ValueError, KeyError) as exc:
            log.warning("ground truth not shown: %s", exc)
            gt = None
    fig = make_subplots(rows=1, cols=2, specs=[[{"type": "scene"}, {"type": "scene"}]],
                        subplot_titles=("ground truth" if gt_mesh is not None else "ground truth: not available",
                                        "prediction"), horizontal_spacing=0.02)
    gt_traces, per_pred = 0, []
    if gt_mesh is not None:
        fig.add_trace(_shaded_mesh(*gt_mesh, "ground truth (T-SDF, level 0)", GT_COLOR), row=1, col=1)
        gt_traces = 1
    summary = {"id": object_id, "frame": "canonical", "predictions": [], "gt_faces": 0 if gt_mesh is None else
               int(len(gt_mesh[1]))}
    touches = _gt_touches(gt, gi) if gt is not None else None
    for n, (label, loc) in enumerate(preds):
        g = open_store(loc, "r")
        i = find_object(g, object_id)
        st, errs = reconstruction_status(g)
        sdf = np.asarray(read_object(g, "sdf", i), np.float32)
        visible = n == len(preds) - 1
        kw = dict(legendgroup=label, visible=visible)
        added = 0
        try:
            v, f = marching_cubes_mesh(sdf, *grid_of(g["sdf"]))
            fig.add_trace(_shaded_mesh(v, f, f"{label}: prediction", PRED_COLOR, **kw), row=1, col=2)
            faces = int(len(f))
        except ValueError:
            note = "no surface" + (f" ({errs[i]})" if st[i] != OK and errs[i] else "")
            fig.add_trace(go.Scatter3d(x=[0.0], y=[0.0], z=[0.0], mode="text", text=[note], name=f"{label}: {note}",
                                       **kw), row=1, col=2)
            faces = 0
        added += 1
        contacts = None
        if "actions" in g:
            contacts = _gt_contacts(touches, g["actions"][i])
        if contacts is not None:
            for col in (1, 2):
                fig.add_trace(_points(contacts, f"{label}: contact patches given", PATCH_COLORS[0],
                                      showlegend=col == 2, **kw), row=1, col=col)
                added += 1
        per_pred.append(added)
        summary["predictions"].append({"label": label, "faces": faces,
                                       "contact_points": 0 if contacts is None else int(len(contacts))})
    if len(preds) > 1:
        buttons = []
        for n, (label, _) in enumerate(preds):
            vis = [True] * gt_traces + [k == n for k, c in enumerate(per_pred) for _ in range(c)]
            buttons.append(dict(label=label, method="restyle", args=[{"visible": vis}]))
        fig.update_layout(updatemenus=[dict(type="buttons", direction="right", buttons=buttons, active=len(preds) - 1,
                                            x=0.5, xanchor="center", y=1.0, yanchor="bottom", showactive=True)])
    cube = (-1.0, 1.0)  # the canonical grid; widened if a shape or patch leaves it
    for t in fig.data:
        for c in (t.x, t.y, t.z):
            a = np.asarray(c, np.float64) if c is not None else np.zeros(0)
            a = a[np.isfinite(a)]
            if len(a):
                cube = (min(cube[0], float(a.min())), max(cube[1], float(a.max())))
    fig.update_layout(title=dict(text=_esc(f"{object_id} (canonical frame)")), scene=_scene(cube), scene2=_scene(cube),
                      margin=dict(l=0, r=0, t=90, b=0), height=700)
    summary["traces"] = len(fig.data)
    return fig, summary


# --- the page -----------------------------------------------------------------------------------------

def write_page(fig, out: Path, plotlyjs: str = "inline") -> Path:
    """Write the figure as one offline HTML page (plotly.js inline, or beside it as plotly.min.js)."""
    import plotly.io as pio

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    html = pio.to_html(fig, include_plotlyjs=True if plotlyjs == "inline" else "directory", full_html=True,
                       post_script=MARK_JS, config={"displaylogo": False, "responsive": True})
    head = f'<head><meta http-equiv="Content-Security-Policy" content="{CSP}">{VIOLATION_JS}'
    if "<head>" not in html:
        raise RuntimeError("plotly's page has no <head>")  # plotly changed its template
    html = html.replace("<head>", head, 1)
    if plotlyjs == "directory":
        from plotly.offline import get_plotlyjs

        js = out.parent / "plotly.min.js"
        text = get_plotlyjs()
        if not js.is_file() or js.stat().st_size != len(text.encode()):
            write_text_atomic(js, text)
    write_text_atomic(out, html)
    return out


def show_html(cfg: HtmlViewConfig) -> tuple[Path, dict]:
    """`t2s-data show --html`: the page of one object of a data or reconstruction store."""
    cfg.validate()
    g = open_store(cfg.store, "r")
    if is_reconstruction(g):
        if cfg.grasps:
            raise ConfigError("--grasps: a reconstruction store holds T-SDFs only (its page shows the contact "
                              "patches of the grasps it was given)")
        status, _ = reconstruction_status(g)
        if cfg.object_id is None:
            done = np.flatnonzero(status == OK)
            if not len(done):
                raise StoreError(f"no object of the reconstruction store {cfg.store} was reconstructed")
            oid = str(g["ids"][int(done[0])])
        else:
            oid = str(g["ids"][find_object(g, cfg.object_id)])
        fig, summary = reconstruction_figure(g.attrs.get("gt_store"), oid,
                                             [(str(g.attrs.get("method", "reconstruction")), cfg.store)])
    else:
        fig, summary = object_figure(cfg.store, cfg.object_id, cfg.grasps, cfg.mode)
    return write_page(fig, cfg.out, cfg.plotlyjs), summary
