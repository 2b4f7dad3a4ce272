"""Importing the project prints nothing: no mujoco "Failed to import warp" lines (its optional,
CUDA-only backend), no log lines; and the filter that holds those back passes everything else."""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EVERY_MODULE = """
import importlib, pkgutil
import fsrnn_jax, envs, experiments, benchmarks
for pkg in (fsrnn_jax, envs, experiments, benchmarks):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if not m.name.endswith("__main__"):
            importlib.import_module(m.name)
"""


def _python(code):
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))


def test_import_fsrnn_jax_prints_nothing():
    p = _python("import fsrnn_jax")
    assert (p.returncode, p.stdout, p.stderr) == (0, "", "")


def test_importing_every_module_prints_nothing():
    p = _python(EVERY_MODULE)
    assert p.returncode == 0, p.stderr
    assert (p.stdout, p.stderr) == ("", "")


def test_the_import_filter_passes_other_output():
    import envs

    printed = ("Failed to import warp: No module named 'warp'\n"
               "a real warning\n"
               "Failed to import mujoco_warp: No module named 'warp'\n"
               "  Failed to import warp: (indented: not mujoco's line)\n")
    assert envs.without_warp_lines(printed) == (
        "a real warning\n  Failed to import warp: (indented: not mujoco's line)\n")
