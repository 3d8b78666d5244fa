"""Tests of the ``artseg`` command line (torch_artseg.cli): outputs, exit codes, messages.

Bad input must give exit code 2 and one line ``artseg: error: ...`` on stderr, never a
traceback. Fast tracker flags keep the runs short; part counts are not asserted (the
tracker is still being tuned).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

import torch_artseg.pipeline as pipeline
from torch_artseg.cli import main
from torch_artseg.data import robot_arm_2link
from torch_artseg.io import validate_summary, write_png
from torch_artseg.pipeline import write_synthetic_frames

FAST = ["--iterations", "2", "--samples", "32", "--spacing", "5"]


@pytest.fixture(scope="module")
def seq():
    return robot_arm_2link(frames=8, seed=2)


def error_line(capsys):
    """The captured stderr, checked to be exactly one ``artseg: error:`` line."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("artseg: error: "), err
    return lines[0]


def test_fit_writes_contract_and_prints_summary(seq, tmp_path, capsys):
    write_synthetic_frames(seq.frames[:4], tmp_path / "in")
    rc = main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--max-parts", "3", *FAST])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "0/4 [" in cap.err and "frame/s" in cap.err  # the progress bar went to stderr
    assert "Traceback" not in cap.err
    assert "fitted 4 frames (320x240)" in cap.out
    assert "parts:" in cap.out and "joints" in cap.out and "frames/s" in cap.out
    assert str(tmp_path / "out") in cap.out
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    validate_summary(s, image_size=(320, 240))
    assert s["frames"] == 4 and s["complete"]
    assert len(s["parts"]) <= 3
    for name in ("parts.csv", "joints.csv", "labels/0003.png", "overlay/0003.png"):
        assert (tmp_path / "out" / name).is_file()


def test_fit_with_masks_quiet(seq, tmp_path, capsys):
    write_synthetic_frames(seq.frames[:2], tmp_path / "in")
    (tmp_path / "m").mkdir()
    for i in range(2):
        write_png(tmp_path / "m" / f"{i:04d}.png", (seq.labels[i] > 0).astype(np.uint8) * 255)
    rc = main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--masks", str(tmp_path / "m"),
               "--quiet", *FAST])
    cap = capsys.readouterr()
    assert rc == 0 and cap.out == "" and cap.err == ""
    lab = cv2.imread(str(tmp_path / "out" / "labels" / "0001.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(lab > 0, seq.labels[1] > 0)


def test_corrupt_frame_keeps_finished_frames(seq, tmp_path, capsys):
    write_synthetic_frames(seq, tmp_path / "in")
    (tmp_path / "in" / "0005.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    out = tmp_path / "out"
    rc = main(["fit", str(tmp_path / "in"), "--out", str(out), "--quiet", *FAST])
    assert rc == 2
    line = error_line(capsys)
    assert "frame 5" in line and "0005.png" in line
    names = [f"{i:04d}.png" for i in range(5)]
    assert sorted(p.name for p in (out / "labels").iterdir()) == names
    assert sorted(p.name for p in (out / "overlay").iterdir()) == names
    s = json.loads((out / "summary.json").read_text())
    validate_summary(s, image_size=(320, 240))
    assert s["frames"] == 5 and s["input_frames"] == 8 and not s["complete"]
    rows = (out / "parts.csv").read_text().splitlines()[1:]
    assert {int(r.split(",")[0]) for r in rows} == set(range(5))


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["fit", str(tmp_path / "empty"), "--out", str(tmp_path / "out")]) == 2
    assert "no image files" in error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_missing_input(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nope"), "--out", str(tmp_path / "out")]) == 2
    assert "does not exist" in error_line(capsys)


def test_not_a_video(tmp_path, capsys):
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"definitely not a video\n" * 50)
    assert main(["fit", str(clip), "--out", str(tmp_path / "out")]) == 2
    assert "video" in error_line(capsys)


def test_not_a_video_one_line_in_a_fresh_process(tmp_path):
    """Run as a program, the error is the only line on stderr: FFmpeg's own complaint
    about the file (inside OpenCV) is silenced unless the user set its log level."""
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"definitely not a video\n" * 50)
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    code = ("import sys; from torch_artseg.cli import main; "
            f"sys.exit(main(['fit', {str(clip)!r}, '--out', {str(tmp_path / 'out')!r}]))")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "video" in lines[0], run.stderr


def test_mixed_size_frames(seq, tmp_path, capsys):
    write_synthetic_frames(seq.frames[:1], tmp_path / "in")
    write_png(tmp_path / "in" / "0001.png", np.ascontiguousarray(seq.frames[1, :120, :160]))
    rc = main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet", *FAST])
    assert rc == 2
    line = error_line(capsys)
    assert "frame 1" in line and "same size" in line
    assert (tmp_path / "out" / "labels" / "0000.png").is_file()


def test_frame_without_object(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    for i in range(3):
        write_png(tmp_path / "in" / f"{i:04d}.png", np.full((60, 80, 3), 120, np.uint8))
    rc = main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet", *FAST])
    assert rc == 2
    line = error_line(capsys)
    assert "no object" in line and "frame 0" in line


def test_usage_errors(tmp_path, capsys):
    assert main(["fit", str(tmp_path)]) == 2  # --out missing
    assert "--out" in capsys.readouterr().err
    assert main(["fit", str(tmp_path), "--out", str(tmp_path / "o"), "--max-parts", "0"]) == 2
    assert "positive integer" in capsys.readouterr().err
    assert main([]) == 2
    capsys.readouterr()
    assert main(["--help"]) == 0
    assert "fit" in capsys.readouterr().out


def test_output_path_is_a_file(seq, tmp_path, capsys):
    write_synthetic_frames(seq.frames[:1], tmp_path / "in")
    (tmp_path / "out").write_text("x")
    assert main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "not a folder" in error_line(capsys)


def test_internal_error_and_debug(seq, tmp_path, capsys, monkeypatch):
    write_synthetic_frames(seq.frames[:1], tmp_path / "in")

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(pipeline, "run_sequence", boom)
    argv = ["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet"]
    assert main(argv) == 1
    line = error_line(capsys)
    assert "boom" in line and "--debug" in line
    with pytest.raises(RuntimeError, match="boom"):
        main(argv + ["--debug"])


def test_keyboard_interrupt(seq, tmp_path, capsys, monkeypatch):
    write_synthetic_frames(seq.frames[:1], tmp_path / "in")

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_sequence", stop)
    assert main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "interrupted" in error_line(capsys)


def test_demo(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "demo"
    rc = main(["demo", "--frames", "10", "--out", str(out), "--sequence", "arm", *FAST])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert (out / "parameters.png").is_file()
    assert cv2.imread(str(out / "parameters.png")) is not None
    assert sorted(p.name for p in (out / "frames").iterdir()) == [f"{i:04d}.png" for i in range(10)]
    assert (out / "overlay" / "0009.png").is_file() and (out / "labels" / "0009.png").is_file()
    s = json.loads((out / "summary.json").read_text())
    validate_summary(s, image_size=(320, 240))
    assert s["frames"] == 10
    assert str(out / "overlay") in cap.out and str(out / "parameters.png") in cap.out
    assert "ground truth" in cap.out and "2 true" in cap.out


def test_python_dash_m_exit_code(tmp_path):
    (tmp_path / "empty").mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "torch_artseg", "fit", str(tmp_path / "empty"), "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("artseg: error: ") and len(proc.stderr.strip().splitlines()) == 1


def test_fit_video(seq, tmp_path, capsys):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240))
    assert writer.isOpened()
    for f in seq.frames[:3]:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    rc = main(["fit", str(path), "--out", str(tmp_path / "out"), "--quiet", *FAST])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    validate_summary(s, image_size=(320, 240))
    assert s["frames"] == 3 and s["input"] == str(path)
    assert (tmp_path / "out" / "overlay" / "0002.png").is_file()


def _fit_with_and_without(flag, argument, seq, tmp_path, capsys, monkeypatch):
    """Run ``artseg fit`` on 3 frames without and with ``flag``; the values of
    ``run_sequence``'s keyword ``argument`` in the two calls."""
    import torch_artseg.pipeline as pipeline

    seen = []
    real = pipeline.run_sequence

    def spy(*args, **kwargs):
        seen.append(kwargs.get(argument, "not given"))
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "run_sequence", spy)
    write_synthetic_frames(seq.frames[:3], tmp_path / "in")
    for extra in ([], [flag]):
        rc = main(["fit", str(tmp_path / "in"), "--out", str(tmp_path / f"out{len(extra)}"), "-q", *FAST, *extra])
        assert rc == 0, capsys.readouterr().err
    return seen


def test_moving_camera_turns_the_background_memory_off(seq, tmp_path, capsys, monkeypatch):
    seen = _fit_with_and_without("--moving-camera", "segmenter", seq, tmp_path, capsys, monkeypatch)
    assert seen[0] is None  # the default segmenter (with its memory)
    assert seen[1].background_memory == 0


def test_dark_rim_fits_the_rim_found_by_its_profile(seq, tmp_path, capsys, monkeypatch):
    seen = _fit_with_and_without("--dark-rim", "segmenter", seq, tmp_path, capsys, monkeypatch)
    assert seen[0] is None  # the default segmenter (the dark rim labelled, not fitted)
    assert seen[1].dark_rim == 0.6 and seen[1].dark_rim_in_mask and seen[1].background_memory > 0


def test_nearest_labels_turns_the_overlap_order_off(seq, tmp_path, capsys, monkeypatch):
    seen = _fit_with_and_without("--nearest-labels", "overlap", seq, tmp_path, capsys, monkeypatch)
    assert seen == [True, False]


def test_keep_border_fits_the_image_border_as_outline(seq, tmp_path, capsys, monkeypatch):
    seen = _fit_with_and_without("--keep-border", "image_border", seq, tmp_path, capsys, monkeypatch)
    assert seen == ["cut", "keep"]
