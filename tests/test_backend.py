"""libLLVM discovery and variant selection."""

from __future__ import annotations

import pytest

from render import backend
from render.errors import BackendError


def _fake_libs(tmp_path, names):
    for name in names:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"\x7fELF")
    return (str(tmp_path / "*" / "libLLVM*.so*"), str(tmp_path / "libLLVM*.so*"), str(tmp_path / "llvm-*" / "lib" / "libLLVM*.so*"))


@pytest.mark.parametrize("path,version", [("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", 19),
                                          ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", 19),
                                          ("/usr/lib/llvm-17/lib/libLLVM.so", 17),
                                          ("/usr/lib/x86_64-linux-gnu/libLLVM-14.0.6.so.1", 14),
                                          ("/opt/homebrew/opt/llvm/lib/libLLVM.dylib", None)])
def test_version_is_read_from_the_path(path, version):
    assert backend.llvm_version_from_path(path) == version


def test_newest_usable_llvm_is_chosen_and_exported(tmp_path):
    patterns = _fake_libs(tmp_path, ["libLLVM-14.so", "libLLVM-15.so.1", "libLLVM-19.so", "llvm-17/lib/libLLVM.so"])
    env = {}
    chosen = backend.ensure_libllvm(patterns, environ=env)
    assert chosen.name == "libLLVM-19.so"
    assert env["DRJIT_LIBLLVM_PATH"] == str(chosen)


def test_only_old_llvm_gives_an_install_hint(tmp_path):
    patterns = _fake_libs(tmp_path, ["libLLVM-14.so", "libLLVM-15.so"])
    with pytest.raises(BackendError, match="apt-get install libllvm19") as info:
        backend.ensure_libllvm(patterns, environ={})
    assert "LLVM 15" in str(info.value) and "\n" not in str(info.value)


def test_no_llvm_at_all(tmp_path):
    with pytest.raises(BackendError, match="no libLLVM >= 16 found"):
        backend.ensure_libllvm((str(tmp_path / "nothing*"),), environ={})


def test_user_setting_is_respected_or_refused(tmp_path):
    lib = tmp_path / "libLLVM-18.so"
    lib.write_bytes(b"x")
    env = {"DRJIT_LIBLLVM_PATH": str(lib)}
    assert backend.ensure_libllvm((), environ=env) == lib
    old = tmp_path / "libLLVM-15.so"
    old.write_bytes(b"x")
    with pytest.raises(BackendError, match="crashes Dr.Jit"):
        backend.ensure_libllvm((), environ={"DRJIT_LIBLLVM_PATH": str(old)})
    with pytest.raises(BackendError, match="does not exist"):
        backend.ensure_libllvm((), environ={"DRJIT_LIBLLVM_PATH": str(tmp_path / "missing.so")})


def test_variant_choice():
    mi = backend.mitsuba("auto")
    assert mi.variant() in backend.SUPPORTED_VARIANTS
    assert backend.mitsuba("llvm_ad_rgb").variant() == "llvm_ad_rgb"
    with pytest.raises(BackendError, match="unknown render variant"):
        backend.mitsuba("scalar_spectral")
    if not backend._cuda_usable(backend.drjit()):
        with pytest.raises(BackendError, match="no usable CUDA"):
            backend.mitsuba("cuda_ad_rgb")


def test_variant_override_from_environment(monkeypatch):
    monkeypatch.setenv(backend.VARIANT_ENV, "bogus")
    with pytest.raises(BackendError, match="bogus"):
        backend.mitsuba()
