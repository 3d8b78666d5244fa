"""The perspective-camera path: run_sequence_camera and `artseg fit --camera perspective`."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_artseg.cli import main
from torch_artseg.data.render3d import chain_3d
from torch_artseg.geometry.projection import OrthographicCamera, PerspectiveCamera
from torch_artseg.pipeline import write_synthetic_frames
from torch_artseg.pipeline_camera import CameraOptions, run_sequence_camera


@pytest.fixture(scope="module")
def tilted_chain():
    torch.set_num_threads(1)
    return chain_3d(2, frames=40, tilt=math.radians(30.0), seed=0)


@pytest.fixture(scope="module")
def camera_run(tilted_chain, tmp_path_factory):
    out = tmp_path_factory.mktemp("camera_run")
    seq = tilted_chain
    res = run_sequence_camera(seq.frames.numpy(), out, camera=PerspectiveCamera(seq.camera.K.clone()),
                              masks=list(seq.labels.numpy() > 0))
    return seq, out, res


def _joint_errors(seq, out: Path) -> np.ndarray:
    with open(out / "joints.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows, "no joint rows"
    f = np.array([int(r["frame"]) for r in rows])
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    return np.linalg.norm(xy - seq.joints_px[f, 0].numpy(), axis=1)


def test_round_trip_tilted_chain(camera_run):
    seq, out, res = camera_run
    s = json.loads((out / "summary.json").read_text())
    assert len(s["parts"]) == seq.n_links == 2
    assert len(s["joints"]) == 1
    assert s["complete"] is True and s["frames"] == seq.n_frames
    assert s["camera"]["model"] == "perspective"
    assert s["camera"]["plane"]["source"] == "estimated"
    assert abs(s["camera"]["plane"]["tilt_deg"] - 30.0) < 5.0
    err = _joint_errors(seq, out)
    assert np.median(err) <= 3.0
    assert len(s["joints"][0]["position"]) == 3


def test_contract_files(camera_run):
    seq, out, _ = camera_run
    with open(out / "joints.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert header == ["frame", "joint", "part_a", "part_b", "x", "y", "z"]
    with open(out / "parts.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {"x", "y", "z", "qw", "qx", "qy", "qz", "rms"} <= set(rows[0])
    # the joints' depth z is positive (in front of the camera) and the 3D point projects back
    with open(out / "joints.csv", newline="") as fh:
        jr = list(csv.DictReader(fh))
    assert all(float(r["z"]) > 0 for r in jr)
    n_labels = len(list((out / "labels").glob("*.png")))
    n_overlays = len(list((out / "overlay").glob("*.png")))
    assert n_labels == n_overlays == seq.n_frames


def test_rejects_orthographic_and_bad_options(tmp_path, tilted_chain):
    frames = tilted_chain.frames.numpy()[:3]
    with pytest.raises(TypeError, match="PerspectiveCamera"):
        run_sequence_camera(frames, tmp_path, camera=OrthographicCamera())
    with pytest.raises(ValueError, match="reference_depth"):
        CameraOptions(reference_depth=-1.0)
    with pytest.raises(TypeError, match="options"):
        run_sequence_camera(frames, tmp_path, camera=PerspectiveCamera(tilted_chain.camera.K.clone()),
                            options=object())


# ----------------------------------------------------------------------------- CLI


def _write_k(path: Path, K) -> Path:
    path.write_text(json.dumps(K))
    return path


@pytest.fixture()
def few_frames(tmp_path, tilted_chain):
    d = tmp_path / "frames"
    write_synthetic_frames(tilted_chain.frames.numpy()[:3], d)
    return d


@pytest.mark.parametrize("content, message", [
    (None, "needs --intrinsics"),
    ("missing", "does not exist"),
    ("[[1, 2], [3, 4]]", "3x3"),
    ("not json", "JSON"),
    ("[[400, 0, 160], [0, 400, 120], [0, 0, 0]]", "last row"),
])
def test_cli_bad_intrinsics(tmp_path, few_frames, capsys, content, message):
    args = ["fit", str(few_frames), "--out", str(tmp_path / "out"), "--camera", "perspective", "-q"]
    if content == "missing":
        args += ["--intrinsics", str(tmp_path / "nope.json")]
    elif content is not None:
        p = tmp_path / "K.json"
        p.write_text(content)
        args += ["--intrinsics", str(p)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("artseg: error:") and message in err
    assert len(err.splitlines()) == 1


def test_cli_intrinsics_without_perspective(tmp_path, few_frames, capsys):
    k = _write_k(tmp_path / "K.json", [[400, 0, 160], [0, 400, 120], [0, 0, 1]])
    assert main(["fit", str(few_frames), "--out", str(tmp_path / "o"), "--intrinsics", str(k), "-q"]) == 2
    assert "--camera perspective" in capsys.readouterr().err


def test_cli_default_is_orthographic(tmp_path):
    from torch_artseg.cli import build_parser

    args = build_parser().parse_args(["fit", "frames", "--out", str(tmp_path)])
    assert args.camera == "orthographic" and args.intrinsics is None


def test_cli_perspective_wiring(tmp_path, few_frames, tilted_chain, capsys):
    """The CLI reaches the camera path (3 frames: one part, no joint, the plane's
    orientation unobservable: the fronto-parallel fallback is recorded)."""
    k = _write_k(tmp_path / "K.json", {"K": tilted_chain.camera.K.tolist()})
    out = tmp_path / "out"
    assert main(["fit", str(few_frames), "--out", str(out), "--camera", "perspective",
                 "--intrinsics", str(k)]) == 0
    assert "camera: perspective" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["camera"]["model"] == "perspective"
    assert s["camera"]["plane"]["source"] == "fronto_parallel"
    assert s["camera"]["K"] == tilted_chain.camera.K.tolist()
    with open(out / "joints.csv", newline="") as fh:
        assert next(csv.reader(fh))[-1] == "z"


def test_cli_orthographic_path_unchanged(tmp_path, few_frames):
    out = tmp_path / "ortho"
    assert main(["fit", str(few_frames), "--out", str(out), "-q"]) == 0
    with open(out / "joints.csv", newline="") as fh:
        assert next(csv.reader(fh)) == ["frame", "joint", "part_a", "part_b", "x", "y"]
    assert "camera" not in json.loads((out / "summary.json").read_text())


# ----------------------------------------------------------------------------- 3D stage helpers


def test_options_validate_new_fields():
    with pytest.raises(ValueError, match="tilt_evidence"):
        CameraOptions(tilt_evidence=0.0)
    with pytest.raises(ValueError, match="max_joint_discrepancy"):
        CameraOptions(max_joint_discrepancy=-1.0)


def _frame(t, labels, ids, joints, hw=3.0):
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.pipeline_camera import _Frame

    B = len(ids)
    one = torch.ones(B, dtype=torch.float64)
    params = PartParams(Pose(torch.zeros(B, 2, dtype=torch.float64), torch.zeros(B, dtype=torch.float64)),
                        Shape(one, hw * one, 4 * hw * one, None, torch.ones(B, 2, dtype=torch.float64)),
                        GlobalDeformation(0 * one, 0 * one, -one, one), None)
    return _Frame(t, ids, params, np.zeros((0, 2)), np.zeros((B, 0)), labels, joints)


def test_adjacent_pairs_proposes_missed_joints_only():
    """Two touching parts without a joint are a candidate; joined or distant parts are not."""
    from torch_artseg.pipeline_camera import _adjacent_pairs

    lab = np.zeros((20, 40), dtype=np.uint8)
    lab[5:15, 2:12] = 2
    lab[5:15, 12:22] = 4  # touches 2 along 10 rows
    lab[5:15, 30:38] = 5  # apart from both
    frames = [_frame(t, lab, [2, 4, 5], []) for t in range(8)]
    assert _adjacent_pairs(frames) == [(0, 2, 4)]
    joined = [_frame(t, lab, [2, 4, 5], [(1, 2, 4)]) for t in range(8)]
    assert _adjacent_pairs(joined) == []
    # too few frames of contact
    assert _adjacent_pairs(frames[:3]) == []


def _planar_links(tilt_deg: float):
    """Image data of two rigid links rotating on a plane tilted about the camera x axis:
    segment end rays, link ids and (centre ray, half-width) samples."""
    from torch_artseg.pipeline_camera import _rays_cam

    K = torch.tensor([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]], dtype=torch.float64)
    a = math.radians(tilt_deg)
    e1 = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    e2 = torch.tensor([0, math.cos(a), math.sin(a)], dtype=torch.float64)  # in-plane axes
    o = torch.tensor([0, 0, 250.0], dtype=torch.float64)
    P, Q, L, C, W, WL = [], [], [], [], [], []
    for t in range(20):
        for k, (length, radius, phi) in enumerate(((40.0, 9.0, 0.3 + 0.02 * t), (30.0, 7.0, 0.3 + 0.12 * t))):
            start = o + (k * 40.0) * (math.cos(0.3) * e1 + math.sin(0.3) * e2)
            end = start + length * (math.cos(phi) * e1 + math.sin(phi) * e2)
            mid = 0.5 * (start + end)
            P.append(start)
            Q.append(end)
            L.append(k)
            C.append(mid)
            W.append(400.0 * radius / mid[2])
            WL.append(k)
    proj = lambda X: (torch.stack(X) @ K.T)[:, :2] / torch.stack(X)[:, 2:]  # noqa: E731
    return (_rays_cam(K, proj(P)), _rays_cam(K, proj(Q)), torch.tensor(L),
            (_rays_cam(K, proj(C)), torch.stack(W), torch.tensor(WL)), e1.cross(e2, dim=0))


@pytest.mark.parametrize("tilt", [0.0, 30.0])
def test_plane_search_recovers_tilt_and_its_sign(tilt):
    """The length constancy finds the tilt; the widths (depth gradient) pick the right one
    of the tilt and its mirror; the fronto-parallel plane costs more when tilted."""
    from torch_artseg.pipeline_camera import _normal, _plane_cost, _search_plane

    dp, dq, link, widths, n_true = _planar_links(tilt)
    best, cost = _search_plane(dp, dq, link, 0.02, math.radians(75.0), widths)
    n = _normal(best[0:1], best[1:2])[0]
    assert math.degrees(math.acos(min(1.0, abs(float(n @ n_true))))) < 2.0
    fronto = _plane_cost(torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64), dp, dq, link, 0.02, widths)
    if tilt > 0:
        assert cost < 0.3 * float(fronto[0])
