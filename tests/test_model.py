"""The feed-forward network: shapes, windows, training, checkpoints, DDP, the shipped checkpoint."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from feedforward.checkpoint import load_model, load_optimizer, save_model, save_optimizer
from feedforward.model import MotionNetwork, NetworkConfig
from feedforward.predict import MotionPredictor, window_plan

TINY = NetworkConfig(width=32, heads=2, shape_tokens=8, shape_layers=1, blocks=2, points=64, fourier_freqs=4,
                     image_size=32, patch=8, decode_chunk=256)


def _inputs(b, t, v, config=TINY, seed=0):
    g = torch.Generator().manual_seed(seed)
    video = torch.rand(b, t, 3, 32, 32, generator=g)
    pts = torch.rand(b, config.points, 3, generator=g) - 0.5
    nrm = torch.nn.functional.normalize(torch.randn(b, config.points, 3, generator=g), dim=-1)
    col = torch.rand(b, config.points, 3, generator=g)
    verts = torch.rand(b, v, 3, generator=g) - 0.5
    vn = torch.nn.functional.normalize(torch.randn(b, v, 3, generator=g), dim=-1)
    vc = torch.rand(b, v, 3, generator=g)
    uv = torch.rand(b, v, 2, generator=g) * 2 - 1
    return video, pts, nrm, col, verts, vn, vc, uv


@pytest.mark.parametrize("frames,vertices", [(1, 10), (12, 1000), (12, 10_000), (300, 10)])
def test_output_shapes(frames, vertices):
    model = MotionNetwork(TINY).eval()
    with torch.no_grad():
        out = model(*_inputs(1, frames, vertices))
    assert out.shape == (1, frames, vertices, 3) and torch.isfinite(out).all()


def test_untrained_network_is_the_static_baseline():
    inputs = _inputs(2, 5, 50)
    out = MotionNetwork(TINY)(*inputs)
    torch.testing.assert_close(out, inputs[4][:, None].expand(-1, 5, -1, -1))


def test_paper_configuration_is_constructible():
    paper = NetworkConfig.paper()
    assert (paper.width, paper.shape_tokens, paper.blocks, paper.points) == (768, 64, 16, 4096)
    model = MotionNetwork(replace(paper, image_encoder="conv"))  # DINOv2 weights are not needed to build it
    assert model.num_parameters() > 100_000_000


def test_window_plan_covers_every_frame_once_after_frame_0():
    for t in (1, 5, 256, 257, 1000):
        plans = window_plan(t, 256, 255)
        assert all(p[0] == 0 and len(p) <= 256 for p in plans)
        rest = np.concatenate([p[1:] for p in plans])
        np.testing.assert_array_equal(np.sort(rest), np.arange(1, t))


class _FrameLocal(torch.nn.Module):
    """A stand-in network whose answer for a frame depends on that frame alone (brightness -> lift)."""

    def __init__(self, config):
        super().__init__()
        self.config = config

    def forward(self, video, points, pn, pc, vertices, normals, colors, uv):
        lift = video.mean(dim=(2, 3, 4))  # [B, T]
        return vertices[:, None] + lift[:, :, None, None] * torch.tensor([0.0, 1.0, 0.0])


def test_windows_are_stitched_in_order():
    import trimesh

    s = trimesh.creation.icosphere(1, radius=0.4)
    v, f = np.asarray(s.vertices, np.float32), np.asarray(s.faces)
    frames = np.random.default_rng(0).random((10, 32, 32, 3)).astype(np.float32)
    windowed = MotionPredictor(_FrameLocal(replace(TINY, window=4, window_stride=3)))
    whole = MotionPredictor(_FrameLocal(replace(TINY, window=16, window_stride=15)))
    a = windowed.predict_normalized(frames, v, f, np.ones_like(v))
    b = whole.predict_normalized(frames, v, f, np.ones_like(v))
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a[3, :, 1] - v[:, 1], frames[3].mean(), atol=1e-6)
    np.testing.assert_array_equal(a[0], v)  # frame 0 is the reference mesh


def test_checkpoint_round_trip(tmp_path):
    model = MotionNetwork(TINY)
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.1)
    save_model(tmp_path / "m.safetensors", model, {"note": "x"})
    back, extra = load_model(tmp_path / "m.safetensors")
    assert extra == {"note": "x"} and back.config == TINY
    inputs = _inputs(1, 3, 20)
    torch.testing.assert_close(back(*inputs), model.eval()(*inputs))
    opt = torch.optim.AdamW(model.parameters())
    model(*inputs).sum().backward()
    opt.step()
    save_optimizer(tmp_path / "o.safetensors", opt, {"step": 1})
    opt2 = torch.optim.AdamW(MotionNetwork(TINY).parameters())
    assert load_optimizer(tmp_path / "o.safetensors", opt2) == {"step": 1}
    torch.testing.assert_close(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    (tmp_path / "bad.safetensors").write_bytes(b"garbage")
    from render.errors import InputError

    with pytest.raises(InputError):
        load_model(tmp_path / "bad.safetensors")


def _tiny_train_args(tmp_path, steps):
    return ["--out", str(tmp_path / "run"), "--cache", str(tmp_path / "cache"), "--steps", str(steps),
            "--clips", "3", "--validation-clips", "1", "--clip-size", "32", "--batch", "2", "--tracked-points", "64",
            "--validate-every", str(steps), "--workers", "0", "--warmup", "2", "--window", "4",
            "--net-width", "32", "--net-heads", "2", "--net-shape-tokens", "8", "--net-shape-layers", "1",
            "--net-blocks", "2", "--net-points", "64", "--net-image-size", "32", "--net-patch", "8"]


def test_short_training_lowers_the_loss(tmp_path):
    import json

    from feedforward import train as T

    config = T.config_from_args(_tiny_train_args(tmp_path, 40) + ["--lr", "2e-3"])
    T.train(config, log=lambda *a: None)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    first, last = np.mean([r["loss"] for r in log[:5]]), np.mean([r["loss"] for r in log[-5:]])
    assert last < 0.8 * first, (first, last)
    assert (tmp_path / "run" / "best.safetensors").is_file()
    # resuming continues from the saved step
    T.train(T.config_from_args(_tiny_train_args(tmp_path, 42)), log=lambda *a: None)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log[-2:]] == [41, 42]


@pytest.mark.timeout(300)
def test_distributed_data_parallel_on_cpu_with_gloo(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "feedforward.train"] + _tiny_train_args(tmp_path, 3)
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[1],
                            timeout=280)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "run" / "last.safetensors").is_file()


def test_ablation_command_prints_the_table(tmp_path, capsys):
    from feedforward import ablate

    args = _tiny_train_args(tmp_path, 2)
    assert ablate.main(args) == 0
    out = capsys.readouterr().out
    assert out.count("\n| ") >= 4 and "no reference token" in out and "val Rec MSE" in out
