"""render.replay: a backward's frames replayed in helper processes give the same bits as in this one."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch
import trimesh

from render import replay
from render.camera import Camera, default_camera
from render.errors import InputError
from render.renderer import RenderConfig, Renderer


def _scene(frames: int = 5):
    s = trimesh.creation.icosphere(3, radius=0.35)
    v = np.asarray(s.vertices, np.float32)
    colors = (0.5 + 0.5 * np.sin(7 * v)).astype(np.float32)
    moved = np.stack([v + np.float32(0.03 * t) * np.sin((3 + t) * v) for t in range(frames)]).astype(np.float32)
    cameras = [default_camera(64, 64), Camera(position=(1.5, 0.3, 1.6), width=64, height=64)]
    return moved, np.asarray(s.faces), colors, cameras


def _gradient(renderer: Renderer, frames: np.ndarray, cameras, still: tuple[int, ...] = ()) -> np.ndarray:
    """The vertex gradient of a loss on colour and coverage; the frames ``still`` get no image gradient."""
    x = torch.tensor(frames, requires_grad=True)
    out = renderer.render(x, cameras)
    keep = torch.ones(len(frames))
    keep[list(still)] = 0
    ramp = torch.linspace(0, 1, 64)
    loss = ((out.rgb * ramp[:, None, None]).sum((1, 2, 3, 4)) * keep).sum() + 0.3 * ((out.alpha ** 2).sum((1, 2, 3)) * keep).sum()
    loss.backward()
    return x.grad.numpy().copy()


@pytest.fixture
def helper():
    """One ready helper (started afresh), closed after the test."""
    replay.close()
    assert replay.start(RenderConfig(threads=1, replay_helpers=1), timeout=60) == 1
    yield
    replay.close()


def test_frames_replayed_by_a_helper_have_the_same_gradients_to_the_bit(helper):
    frames, faces, colors, cameras = _scene()
    here = _gradient(Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=0)), frames, cameras, (2,))
    before = replay.replayed()
    shared = _gradient(Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=1)), frames, cameras, (2,))
    assert replay.replayed() - before == 2  # of the four frames with a gradient, the helper replayed two
    assert np.array_equal(here, shared)
    assert np.abs(here).max() > 0 and not here[2].any()
    assert replay.peak_rss_mb()[0] > 0


def test_a_helper_that_dies_is_replaced_by_this_process_with_one_warning_and_the_same_bits(helper):
    frames, faces, colors, cameras = _scene(3)
    alone = Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=0))
    here, again = (_gradient(alone, frames, cameras) for _ in range(2))  # each call its own seed
    replay._POOL.helpers[0].process.kill()
    replay._POOL.helpers[0].process.wait()
    renderer = Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=1))
    with pytest.warns(RuntimeWarning, match="replay helper failed"):
        after = _gradient(renderer, frames, cameras)
    assert np.array_equal(here, after)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once only: later calls replay here without a word
        assert np.array_equal(again, _gradient(renderer, frames, cameras))


def test_a_helper_left_waiting_by_an_interrupted_call_is_replaced(helper):
    """A call interrupted between sending a share and reading its answer (Ctrl-C in a notebook) leaves that answer
    in the pipe; the next call must not read it as its own."""
    frames, faces, colors, cameras = _scene(3)
    renderer = Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=1))
    job = (1, frames[1], None, np.ones((2, 64, 64), np.float32))
    replay._POOL.helpers[0].send(renderer, [job], cameras, seed=5)  # never received
    here = _gradient(Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=0)), frames, cameras)
    assert replay.start(RenderConfig(threads=1, replay_helpers=1), timeout=60) == 1  # the replacement
    before = replay.replayed()
    assert np.array_equal(here, _gradient(renderer, frames, cameras))
    assert replay.replayed() > before


def test_shares_balance_the_passes_and_keep_the_first_job_here():
    jobs = [(t, None, *(("c", "s") if t % 2 else (None, "s"))) for t in (5, 4, 3, 2, 1)]
    shares = replay._shares(jobs, 2)
    assert shares[0][0][0] == 5  # the frame the forward left in this process's scene
    assert sorted(t for share in shares for t, *_ in share) == [1, 2, 3, 4, 5]
    cost = [sum(g is not None for job in share for g in job[2:]) for share in shares]
    assert abs(cost[0] - cost[1]) <= 1, cost


def test_numpy_numbers_in_the_settings_and_cameras_reach_the_helper(helper):
    frames, faces, colors, cameras = _scene(3)
    cameras = [Camera(position=(0.0, 0.0, 2.2), width=np.int64(64), height=np.int64(64)), cameras[1]]
    here = _gradient(Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=0)), frames, cameras)
    before = replay.replayed()
    config = RenderConfig(spp=np.int64(2), seed=np.int64(0), threads=1, replay_helpers=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(here, _gradient(Renderer(faces, colors, config), frames, cameras))
    assert replay.replayed() > before


def test_helpers_only_for_replays_on_one_thread_and_bad_counts_refused():
    assert replay.helper_count(RenderConfig(threads=None)) == 0  # several threads: nothing to gain, nothing to keep
    assert replay.helper_count(RenderConfig(threads=1), "cuda_ad_rgb") == 0  # a GPU replays in parallel itself
    assert replay.helper_count(RenderConfig(threads=1, replay_helpers=0)) == 0
    assert replay.helper_count(RenderConfig(threads=1, replay_helpers=2)) == 2
    assert 0 <= replay.helper_count(RenderConfig(threads=1)) <= replay.MAX_DEFAULT_HELPERS
    with pytest.raises(InputError):
        RenderConfig(replay_helpers=-1)
    from refine.optimize import RefineConfig, Refiner

    with pytest.raises(InputError):
        RefineConfig(replay_helpers=-2)
    s = trimesh.creation.icosphere(1)
    r = Refiner(np.asarray(s.vertices, np.float32), np.asarray(s.faces), np.full((len(s.vertices), 3), 0.5, np.float32),
                RefineConfig(replay_helpers=0))
    assert r.renderer.config.replay_helpers == 0 and r.renderer.config.threads == 1
    assert Refiner(r.rest, r.faces, r.colors).renderer.config.replay_helpers is None


def test_messages_keep_arrays_and_missing_ones():
    stream = io.BytesIO()
    arrays = [np.arange(6, dtype=np.float32).reshape(2, 3), None, np.array([[1, 2]], np.int32)]
    replay._write(stream, {"frames": [3, 1]}, arrays)
    stream.seek(0)
    header, back = replay._read(stream)
    assert header == {"frames": [3, 1]}
    assert back[1] is None and np.array_equal(back[0], arrays[0]) and back[2].dtype == np.int32
    with pytest.raises(EOFError):
        replay._read(io.BytesIO(stream.getvalue()[:-3]))


def test_a_refinement_with_a_helper_is_the_same_to_the_bit(helper):
    from refine.optimize import RefineConfig, Refiner, View

    s = trimesh.creation.icosphere(2, radius=0.3)
    v = np.asarray(s.vertices, np.float32)
    f, c = np.asarray(s.faces, np.int32), np.clip(0.5 + v / 0.6, 0, 1).astype(np.float32)
    gt = np.stack([v, v + [0.06, 0.0, 0.0], v + [0.0, -0.06, 0.0], v + [0.03, 0.03, 0.0]]).astype(np.float32)
    cam = default_camera(48, 48)
    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    raw = np.repeat(v[None], 4, axis=0)
    runs = {}
    for helpers in (0, 1):
        before = replay.replayed()
        cfg = RefineConfig(iters=8, size=48, frames_per_iter=3, nodes=16, curriculum=0, replay_helpers=helpers)
        runs[helpers] = Refiner(v, f, c, cfg).refine(raw, [View(cam, rgb[:, 0], alpha[:, 0])]).vertices
        assert (replay.replayed() > before) == (helpers == 1)
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], raw)


def test_helpers_end_with_the_process_that_started_them_even_when_it_is_killed():
    import os
    import signal
    import subprocess
    import sys
    import time

    code = ("from render import replay\n"
            "from render.renderer import RenderConfig\n"
            "assert replay.start(RenderConfig(threads=1, replay_helpers=1), timeout=60) == 1\n"
            "print(replay._POOL.helpers[0].process.pid, flush=True)\n"
            "import time; time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    pid = int(parent.stdout.readline())
    os.kill(pid, 0)  # the helper runs
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
            with open(f"/proc/{pid}/stat") as stat:  # a zombie has ended (its reaper may be slow)
                if stat.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return
        except (ProcessLookupError, FileNotFoundError):
            return
        try:  # reap it if it was ours (it is the killed parent's child: init reaps it)
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.1)
    raise AssertionError("the helper outlived its parent")


def test_a_forked_child_leaves_the_helpers_to_its_parent(helper):
    """After os.fork the child drops its copies of the pipes, so a helper still sees the end of its input when the
    parent closes it while the child lives (it would otherwise wait, and be killed, after 5 s); the parent's helper
    keeps working."""
    import os
    import signal
    import time

    frames, faces, colors, cameras = _scene(3)
    here = _gradient(Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=0)), frames, cameras)
    pid = os.fork()
    if pid == 0:  # the child: holds on for a while, reporting through its exit status only
        ok = not replay._POOL.helpers and replay._POOL.pid == os.getpid()
        time.sleep(30)
        os._exit(0 if ok else 1)
    try:
        before = replay.replayed()
        shared = _gradient(Renderer(faces, colors, RenderConfig(spp=2, threads=1, replay_helpers=1)), frames, cameras)
        assert np.array_equal(here, shared) and replay.replayed() > before
        helper_process = replay._POOL.helpers[0].process
        replay.close()
        assert helper_process.returncode == 0  # it ended on the end of its input, not killed after the wait
    finally:
        os.kill(pid, signal.SIGTERM)
        os.waitpid(pid, 0)


def test_a_helper_needs_no_torch():
    """What a helper imports (render.replay's _serve: render.camera and render.renderer) leaves torch unloaded: 0.19 GB
    less for each helper, and a quicker start; the renderer's torch operation lives in render.autograd."""
    import subprocess
    import sys

    code = ("import sys\n"
            "import render.replay, render.camera, render.renderer\n"
            "print('torch' in sys.modules)\n"
            "from render.renderer import MeshRenderFunction\n"
            "print(MeshRenderFunction.__module__, 'torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "render.autograd", "True"]
