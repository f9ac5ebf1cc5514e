"""render-demo end to end, and its handling of bad input (one line, exit code 2, no output)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from render.io.gltf import load_animation
from render.io.video import read_video

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "wiggle.glb"


def run(*args, cwd=None):
    exe = shutil.which("render-demo", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "render.cli"]
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    result = run(EXAMPLE, "--out", out, "--size", 48, "--spp", 2, "--fps", 6, "--quiet")
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == [".mesh4d-output", "animation.glb", "config.json", "sequence.npz", "views.mp4"]
    source = load_animation(EXAMPLE, fps=6)
    with np.load(out / "sequence.npz") as data:
        np.testing.assert_allclose(data["vertices"], source.vertices, atol=1e-6)  # input coordinates kept
    video = read_video(out / "views.mp4")
    assert video.num_frames == source.num_frames and video.frames.shape[1:3] == (48, 4 * 48)
    report = json.loads((out / "config.json").read_text())
    assert report["config"]["size"] == 48 and report["frames"] == source.num_frames
    # an existing output is kept without --overwrite
    again = run(EXAMPLE, "--out", out, "--size", 48, "--quiet")
    assert again.returncode == 2 and "exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert (out / "views.mp4").stat().st_size > 0


@pytest.mark.parametrize("args,message", [
    (["missing.glb"], "not found"),
    (["{bad}"], "cannot read glTF"),
    (["{example}", "--size", "5"], "--size"),
    (["{example}", "--spp", "0"], "--spp"),
    (["{example}", "--fps", "nan"], "--fps"),
    (["{example}", "--fps", "1e-9"], "--fps"),  # once one frame of a 24 fps video, its config saying 1e-9
    (["{example}", "--size", "abc"], "invalid int"),
    (["{example}", "--clip", "nope"], "no clip"),
    (["{example}", "--camera", "{badcam}"], "cannot read camera"),
    (["{example}", "--bogus"], "unrecognized"),
    (["{example}", "--max-frames", "3"], "more than 3 frames"),
    (["{example}", "--max-frames", "-1"], "--max-frames"),
])
def test_bad_input_gives_one_line_and_exit_code_2(tmp_path, args, message):
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"glTF\x02\x00\x00\x00" + b"\x01" * 40)
    badcam = tmp_path / "cam.json"
    badcam.write_text("{not json")
    args = [a.format(example=EXAMPLE, bad=bad, badcam=badcam) for a in args]
    out = tmp_path / "out"
    result = run(*args, "--out", out, "--quiet", cwd=tmp_path)
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_an_output_folder_holding_the_input_is_refused(tmp_path):
    folder = tmp_path / "job"
    folder.mkdir()
    shutil.copy(EXAMPLE, folder / "wiggle.glb")
    result = run(folder / "wiggle.glb", "--out", folder, "--overwrite", "--size", 32, "--spp", 1, "--quiet")
    assert result.returncode == 2 and "holds the input" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    assert (folder / "wiggle.glb").read_bytes() == EXAMPLE.read_bytes()


def test_run_cli_turns_path_errors_into_one_line_and_keeps_other_tracebacks(capsys):
    import errno

    from render.console import run_cli

    def missing(argv):
        open("/no/such/folder/file.json")

    assert run_cli(missing, []) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: /no/such/folder/file.json: No such file or directory", err

    def renamed(argv):
        raise FileExistsError(errno.EEXIST, "File exists", "a.tmp", None, "b")

    assert run_cli(renamed, []) == 2
    assert capsys.readouterr().err.strip() == "error: a.tmp: b: File exists"

    def pipe(argv):
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    assert run_cli(pipe, []) == 1 and not capsys.readouterr().err

    def broken_install(argv):
        raise OSError(errno.EIO, "Input/output error")

    with pytest.raises(OSError):  # not a path the user gave: the traceback stays
        run_cli(broken_install, [])


def test_check_output_dir_skips_empty_inputs_and_refuses_folders_holding_them(tmp_path):
    from render.errors import OutputError
    from render.io.atomic import check_output_dir

    assert check_output_dir(tmp_path / "out", inputs=["", None]) == tmp_path / "out"
    (tmp_path / "in.mp4").write_bytes(b"x")
    with pytest.raises(OutputError, match="holds the input"):
        check_output_dir(tmp_path, overwrite=True, inputs=[tmp_path / "in.mp4"])
    with pytest.raises(OutputError, match="not a folder"):
        check_output_dir(tmp_path / "in.mp4", overwrite=True)
    with pytest.raises(OutputError, match="writable folder"):
        check_output_dir(tmp_path / "in.mp4" / "out")


def test_output_dir_refuses_an_empty_name_the_working_folder_and_its_parents(tmp_path, monkeypatch):
    """``--out ""`` or ``--out .`` with --overwrite once replaced the working folder (and deleted what it held);
    ``--out ..`` failed with a traceback and left a folder behind."""
    from render.errors import OutputError
    from render.io.atomic import atomic_dir, check_output_dir

    work = tmp_path / "box" / "work"
    work.mkdir(parents=True)
    (work / "keep.txt").write_text("data")
    monkeypatch.chdir(work)
    for name in ("", " ", ".", "..", str(tmp_path), "/", "../work", "sub/../.."):
        with pytest.raises(OutputError, match="empty|working folder"):
            with atomic_dir(name, overwrite=True) as tmp:
                (tmp / "x").write_text("new")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["box", "keep.txt", "work"]  # nothing left or replaced
    (tmp_path / "home" / "user").mkdir(parents=True)
    monkeypatch.setenv("HOME", str(tmp_path / "home" / "user"))
    for name in (tmp_path / "home" / "user", tmp_path / "home"):
        with pytest.raises(OutputError, match="home folder"):
            check_output_dir(name, overwrite=True)
    assert check_output_dir(tmp_path / "home" / "user" / "out", overwrite=True) == tmp_path / "home" / "user" / "out"
    assert check_output_dir("out/../out2") == work / "out2"  # '..' resolved: the folder's name is out2
    with atomic_dir("out/../out2") as tmp:
        (tmp / "x").write_text("new")
    assert (work / "out2" / "x").read_text() == "new"



def test_overwrite_replaces_only_a_folder_that_a_command_wrote(tmp_path):
    """``render-demo --out <the project's folder> --overwrite`` once replaced the whole source tree."""
    from render.errors import OutputError
    from render.io.atomic import MARKER, atomic_dir

    project = tmp_path / "project"
    project.mkdir()
    (project / "code.py").write_text("precious")
    with pytest.raises(OutputError, match="no mesh4d command wrote"):
        with atomic_dir(project, overwrite=True) as tmp:
            (tmp / "x").write_text("new")
    assert (project / "code.py").read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["project"]
    empty = tmp_path / "empty"
    empty.mkdir()
    for target in (empty, tmp_path / "new"):  # an empty folder, or none: written, with the marker
        with atomic_dir(target, overwrite=True) as tmp:
            (tmp / "x").write_text("first")
        assert (target / MARKER).is_file()
    with atomic_dir(tmp_path / "new", overwrite=True) as tmp:  # an output of ours: replaced
        (tmp / "x").write_text("second")
    assert (tmp_path / "new" / "x").read_text() == "second"
    with atomic_dir(project, overwrite=True, own_only=False) as tmp:  # a cache's own folder, from older code
        (tmp / "x").write_text("cache")
    assert not (project / "code.py").exists()
