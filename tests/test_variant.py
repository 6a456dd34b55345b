"""The Mitsuba variant is chosen in entry points; a missing or broken LLVM gives a clear error."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest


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


def test_library_that_is_not_llvm_is_refused_whatever_its_name(tmp_path):
    fake = tmp_path / "libLLVM-19.so.1"  # the name says 19; the file is no library at all
    fake.write_bytes(b"")
    r = _run("""
        from mitsuface.render import choose_variant, RenderBackendError
        try:
            choose_variant("llvm")
        except RenderBackendError as e:
            print("ERR", e)
    """, {"DRJIT_LIBLLVM_PATH": str(fake)})
    assert r.returncode == 0, r.stderr
    assert "ERR" in r.stdout and "not a loadable library" in r.stdout and "libllvm19" in r.stdout


OLD_LLVM = [p for p in ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", "/usr/lib/llvm-15/lib/libLLVM-15.so",
                        "/usr/lib/x86_64-linux-gnu/libLLVM-14.so.1") if Path(p).is_file()]


@pytest.mark.skipif(not OLD_LLVM, reason="needs an installed LLVM 14 or 15 shared library (apt-get install libllvm15)")
def test_old_llvm_named_plain_libllvm_is_refused_by_its_own_version(tmp_path):
    """An LLVM 15 renamed to plain ``libLLVM.so`` (no version in the name) is still refused."""
    src = Path(OLD_LLVM[0])
    plain = tmp_path / "libLLVM.so"
    try:
        os.link(src, plain)  # a hard link: the resolved path carries no version either
    except OSError:
        shutil.copyfile(src, plain)
    r = _run("""
        from mitsuface.render import choose_variant, RenderBackendError
        from mitsuface.render.variant import probe_llvm_version
        import os
        print("PROBE", probe_llvm_version(os.environ["DRJIT_LIBLLVM_PATH"]))
        try:
            choose_variant("llvm")
        except RenderBackendError as e:
            print("ERR", e)
    """, {"DRJIT_LIBLLVM_PATH": str(plain)})
    assert r.returncode == 0, r.stderr  # the process survived: the library was only loaded in a child
    major = 15 if "15" in src.name else 14
    assert f"PROBE ({major}, 'LLVM {major}." in r.stdout
    assert "ERR" in r.stdout and f"LLVM {major}." in r.stdout and "libllvm19" in r.stdout


def test_installed_llvm_reports_its_version():
    from mitsuface.render.variant import MIN_LLVM, find_libllvm, probe_llvm_version

    path, seen = find_libllvm()
    if path is None:
        pytest.skip(f"no libLLVM >= {MIN_LLVM} installed (seen: {seen})")
    v, found = probe_llvm_version(path)
    assert v is not None and v >= MIN_LLVM and found.startswith(f"LLVM {v}.")
    assert probe_llvm_version("/etc/hostname" if Path("/etc/hostname").exists() else __file__)[0] is None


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
    """Valid inputs (they are checked first), then the missing LLVM is reported with the install hint."""
    from mitsuface.params import RenderParameters

    face = RenderParameters().save(tmp_path / "x.json")
    scene = Path(__file__).resolve().parents[1] / "scenes" / "studio.xml"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "render", str(face), "--scene", str(scene),
                        "--out", str(tmp_path / "o.png")], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM-19.so",
                            "MITSUFACE_NO_CUDA": "1"})
    assert r.returncode == 2 and "apt-get install libllvm19" in r.stderr
