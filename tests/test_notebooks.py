"""Execute the notebooks top to bottom on their tiny config; any cell error fails the test.

A real Jupyter kernel runs them (nbclient), started from a kernelspec written into a temp dir
that points at this interpreter, so the test does not depend on a user-level ``python3``
kernelspec. Only if no kernel can be started at all (e.g. ipykernel missing) are the code cells
exec'd in-process instead. The kernel's working dir and the notebooks' outputs live in
``tmp_path``; nothing is written into the repository except the shared, git-ignored JAX
compilation cache that conftest.py already uses (so reruns skip the compiles).
"""
from __future__ import annotations

import json
import os
import sys
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOKS = ("quickstart.ipynb", "foresight_explained.ipynb")
KERNEL = "fsrnn-jax-test"
CELL_TIMEOUT = 600


@pytest.fixture
def kernel_env(tmp_path, monkeypatch):
    """Environment of the notebook kernel: tiny config, outputs in tmp, the suite's JAX
    backend (CPU, or the GPU of tests/gpu.sh) and precision settings, shared cache, and a
    kernelspec for this interpreter."""
    spec_dir = tmp_path / "jupyter" / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "fsrnn-jax test", "language": "python"}))
    out = tmp_path / "out"
    import jax

    env = {
        "JUPYTER_PATH": str(tmp_path / "jupyter"),
        "FSRNN_NOTEBOOK_TINY": "1",
        "FSRNN_NOTEBOOK_OUT": str(out),
        "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
        "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in os.environ.get("PYTHONPATH", "")
                                                .split(os.pathsep) if p]),
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
    }
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    return out


def _exec_in_process(nb, cwd):
    """Fallback without a kernel: run the code cells in one namespace (magics skipped)."""
    ns = {"__name__": "__main__"}
    old = os.getcwd()
    os.chdir(cwd)
    try:
        for i, cell in enumerate(nb.cells):
            if cell.cell_type != "code":
                continue
            src = "\n".join(line for line in cell.source.splitlines()
                            if not line.lstrip().startswith(("%", "!")))
            try:
                exec(compile(src, f"<cell {i}>", "exec"), ns)
            except Exception as e:  # noqa: BLE001
                raise AssertionError(f"cell {i} failed: {type(e).__name__}: {e}\n{src}") from e
    finally:
        os.chdir(old)


def _run(path, cwd):
    """Execute the notebook in a real kernel; returns it with outputs, or None if it ran in the
    in-process fallback because no kernel could be started."""
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name=KERNEL,
                                     resources={"metadata": {"path": str(cwd)}})
    try:  # start the kernel up front, so a failure here (and only here) means "no kernel"
        client.km = client.create_kernel_manager()
        client.start_new_kernel(cwd=str(cwd))
        client.start_new_kernel_client()
    except Exception as e:  # noqa: BLE001
        print(f"no Jupyter kernel ({type(e).__name__}: {e}); running cells in-process")
        if client.km is not None and client.km.has_kernel:
            client.km.shutdown_kernel(now=True)
        _exec_in_process(nb, cwd)
        return None
    client.execute()  # raises CellExecutionError on the first failing cell
    return nb


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, kernel_env, tmp_path, capsys):
    work = tmp_path / "work"
    work.mkdir()
    t0 = time.perf_counter()
    nb = _run(os.path.join(ROOT, "notebooks", name), work)
    wall = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n{name}: {wall:.1f} s (tiny config)")
    if nb is not None:
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                  if o.get("output_type") == "error"]
        assert not errors, errors
    written = sorted(os.listdir(kernel_env))
    assert any(f.endswith(".png") for f in written), written
    if name == "quickstart.ipynb":
        assert any(f.endswith(".gif") for f in written), written
