"""OpenCL discovery offers only devices that can build kernels.

The unit tests give the discovery a fake runtime (one device builds, one fails as the PoCL
of the pyopencl wheel fails on CPUs its LLVM does not know); the process tests run the real
CLI with only the wheel's PoCL visible (`OCL_ICD_VENDORS`), which on such a CPU must exit 2
with the compiler's error, never a traceback, and on an older CPU must solve.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from solver import DeviceError
from solver.backends import opencl

ROOT = Path(__file__).resolve().parents[1]
LADYBUG = ROOT / "tests" / "data" / "ladybug-problem-49-7776-pre.txt.bz2"
BUILD_ERROR = "error: unknown target CPU 'generic'"


class FakeError(Exception):
    pass


class FakeDevice:
    def __init__(self, name: str, platform: FakePlatform, builds: bool) -> None:
        self.name, self.platform, self.builds = name, platform, builds
        self.int_ptr = id(self)
        self.type, self.extensions, self.version = 2, "cl_khr_fp64", "OpenCL 3.0"
        self.global_mem_size, self.max_compute_units = 2**30, 2


class FakePlatform:
    def __init__(self, name: str, version: str, builds: bool) -> None:
        self.name, self.version, self.int_ptr = name, version, id(self)
        self.devices = [FakeDevice("pthread-cpu", self, builds)]

    def get_devices(self) -> list[FakeDevice]:
        return self.devices


class FakeCL:
    """The few pyopencl names discovery uses."""

    Error = FakeError

    class device_type:  # noqa: N801 - mirrors pyopencl.device_type
        GPU, ACCELERATOR, CPU, CUSTOM = 4, 8, 2, 16

    def __init__(self, platforms: list[FakePlatform]) -> None:
        self.platforms = platforms
        self.builds = 0

    def get_platforms(self) -> list[FakePlatform]:
        return self.platforms

    def Context(self, devices):  # noqa: N802
        return devices[0]

    def Program(self, context, source):  # noqa: N802
        fake = self

        class Program:
            def build(self):
                fake.builds += 1
                if not context.builds:
                    raise FakeError("clBuildProgram failed: BUILD_PROGRAM_FAILURE\n\n"
                                    f"Build on <device>:\n\n{BUILD_ERROR}\nDevice failed")
                return self
        return Program()


@pytest.fixture
def fake_runtime(monkeypatch):
    runtime = FakeCL([FakePlatform("Portable Computing Language", "OpenCL 3.0 PoCL 3.0-rc2 "
                                   "Linux", builds=False),
                      FakePlatform("Portable Computing Language", "OpenCL 3.0 PoCL 3.1 Linux",
                                   builds=True)])
    monkeypatch.setattr(opencl, "_cl", lambda: runtime)
    monkeypatch.setattr(opencl, "_PROBES", {})
    return runtime


def test_a_device_that_cannot_build_is_not_offered(fake_runtime):
    assert [d["spec"] for d in opencl.devices()] == ["opencl:1:0"]
    (left_out,) = opencl.unusable_devices()
    assert left_out["spec"] == "opencl:0:0" and left_out["error"] == BUILD_ERROR


def test_each_device_is_probed_once(fake_runtime):
    opencl.devices()
    opencl.devices()
    opencl.select_device("opencl")
    assert fake_runtime.builds == 2


def test_opencl_selects_the_first_usable_device(fake_runtime):
    assert opencl.select_device("opencl") is fake_runtime.platforms[1].devices[0]


def test_naming_a_device_that_cannot_build_names_its_compiler_error(fake_runtime):
    with pytest.raises(DeviceError) as info:
        opencl.select_device("opencl:0:0")
    message = str(info.value)
    assert "opencl:0:0 (Portable Computing Language PoCL 3.0-rc2 / pthread-cpu)" in message
    assert f"cannot build OpenCL kernels: {BUILD_ERROR}" in message
    assert "pocl-opencl-icd" in message


def test_no_usable_device_at_all(fake_runtime):
    fake_runtime.platforms[1].devices[0].builds = False
    assert opencl.devices() == []
    with pytest.raises(DeviceError, match="no usable OpenCL device for 'opencl'"):
        opencl.select_device("opencl")


def _wheel_icd() -> Path | None:
    try:
        import pyopencl
    except ImportError:
        return None
    icd = Path(pyopencl.__file__).parent / ".libs" / "pocl.icd"
    return icd if icd.exists() else None


def _run(args: list[str], vendors: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OCL_ICD_VENDORS": str(vendors)}
    return subprocess.run([sys.executable, "-m", "solver", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(_wheel_icd() is None, reason="pyopencl's wheel brings no PoCL")
def test_only_the_wheels_pocl_visible_gives_a_clear_exit_or_a_solve(tmp_path):
    """On this machine's CPU the wheel's PoCL either builds (the solve runs) or it does not,
    and then the CLI exits 2 naming the device and the compiler's error."""
    shutil.copy(_wheel_icd(), tmp_path / "pocl.icd")
    listing = _run(["devices", "--json"], tmp_path)
    assert listing.returncode == 0, listing.stderr
    result = _run(["solve", str(LADYBUG), "--device", "opencl", "--max-iterations", "1"],
                  tmp_path)
    assert "Traceback" not in result.stderr
    if listing.stdout.strip() == "[]":
        assert result.returncode == 2, result.stderr
        assert "cannot build OpenCL kernels: error:" in result.stderr
        assert "no usable OpenCL device for 'opencl'" in result.stderr
        assert result.stdout == ""
    else:
        assert result.returncode == 0, result.stderr
