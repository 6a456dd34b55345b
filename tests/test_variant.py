"""The Mitsuba variant is chosen in entry points; a missing or broken LLVM gives a clear error."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap


def _run(code: str, env_extra: dict) -> subprocess.CompletedProcess:
    env = {**os.environ, **env_extra}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env=env, timeout=120)


def test_import_selects_no_variant():
    r = _run("""
        import mitsuface, mitsuface.model, mitsuface.io, mitsuface.fit.schedule, mitsuface.render
        import mitsuba as mi
        print(mi.variant())
    """, {})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "None"


def test_old_llvm_is_refused_with_install_hint(tmp_path):
    fake = tmp_path / "libLLVM-15.so.1"
    fake.write_bytes(b"")
    r = _run("""
        from mitsuface.render import choose_variant, RenderBackendError
        try:
            choose_variant("llvm")
        except RenderBackendError as e:
            print("ERR", e)
    """, {"DRJIT_LIBLLVM_PATH": str(fake)})
    assert r.returncode == 0, r.stderr
    assert "ERR" in r.stdout and "LLVM 15" in r.stdout and "libllvm19" in r.stdout


def test_missing_llvm_path_is_reported():
    r = _run("""
        from mitsuface.render import choose_variant, RenderBackendError
        try:
            choose_variant("llvm")
        except RenderBackendError as e:
            print("ERR", e)
    """, {"DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM-19.so"})
    assert "ERR" in r.stdout and "does not exist" in r.stdout


def test_cli_reports_backend_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "render", "x.json", "--scene", "s.xml",
                        "--out", str(tmp_path / "o.png")], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM-19.so",
                            "MITSUFACE_NO_CUDA": "1"})
    assert r.returncode == 2 and "apt-get install libllvm19" in r.stderr
