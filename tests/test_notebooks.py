"""The notebooks: executed top to bottom on their tiny config by the command that stores them
(``experiments.notebooks.execute``; any cell error fails the test), and the stored notebooks'
outputs checked against the code they were stored with.

A real Jupyter kernel runs them (nbclient), from a kernelspec written into a temp dir that
points at this interpreter, so the test does not depend on a user-level ``python3``
kernelspec. Only if no kernel can be started at all (e.g. ipykernel missing) are the code cells
exec'd in-process instead. The figures go to ``tmp_path``; nothing is written into the
repository except the shared, git-ignored JAX compilation cache that conftest.py already uses
(so reruns skip the compiles).
"""
from __future__ import annotations

import copy
import os
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

from experiments import notebooks  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _path(name):
    return os.path.join(ROOT, "notebooks", name + ".ipynb")


def _kernel_env():
    """The suite's JAX backend (CPU, or the GPU of tests/gpu.sh), precision settings and
    compilation cache in the kernel too."""
    import jax

    env = {"JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    env.update({k: os.environ[k] for k in ("FSRNN_MATMUL_PRECISION", "FSRNN_DETERMINISTIC_OPS",
                                           "XLA_PYTHON_CLIENT_MEM_FRACTION",
                                           "XLA_PYTHON_CLIENT_PREALLOCATE") if k in os.environ})
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def _exec_in_process(path, figures, monkeypatch):
    """Fallback without a kernel: run the code cells in one namespace (magics skipped)."""
    nb = nbformat.read(path, as_version=4)
    for k, v in {**_kernel_env(), "FSRNN_NOTEBOOK_TINY": "1",
                 "FSRNN_NOTEBOOK_OUT": figures}.items():
        monkeypatch.setenv(k, v)
    monkeypatch.chdir(os.path.dirname(path))
    ns = {"__name__": "__main__"}
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        src = "\n".join(line for line in cell.source.splitlines()
                        if not line.lstrip().startswith(("%", "!")))
        try:
            exec(compile(src, f"<cell {i}>", "exec"), ns)
        except Exception as e:  # noqa: BLE001
            raise AssertionError(f"cell {i} failed: {type(e).__name__}: {e}\n{src}") from e


@pytest.mark.slow
@pytest.mark.parametrize("name", notebooks.NAMES)
def test_notebook_runs(name, tmp_path, capsys, monkeypatch):
    figures = tmp_path / "out"
    t0 = time.perf_counter()
    try:
        nb = notebooks.execute(_path(name), tiny=True, figures=str(figures), env=_kernel_env())
    except notebooks.NoKernel as e:
        print(f"{e}; running cells in-process")
        nb = None
        _exec_in_process(_path(name), str(figures), monkeypatch)
    wall = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n{name}: {wall:.1f} s (tiny config)")
    written = sorted(os.listdir(figures))
    assert any(f.endswith(".png") for f in written), written
    if name == "quickstart":
        assert any(f.endswith(".gif") for f in written), written
    if nb is None:
        return
    cells = [c for c in nb.cells if c.cell_type == "code"]
    errors = [o for c in cells for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    assert [c.execution_count for c in cells] == list(range(1, len(cells) + 1))
    # what a reader sees: the figures embedded, no mujoco import noise
    mimes = {k for c in cells for o in c.outputs for k in o.get("data", {})}
    assert "image/png" in mimes, mimes
    if name == "quickstart":
        assert "image/gif" in mimes, mimes
    text = "".join(o.get("text", "") for c in cells for o in c.outputs)
    assert "Failed to import" not in text
    stderr = [o.text for c in cells for o in c.outputs if o.get("name") == "stderr"]
    assert not stderr, stderr  # no warnings for a reader to learn to ignore
    # stored as the command stores it: the record matches the code, and reads back so
    assert nb.metadata[notebooks.RECORD]["config"] == "tiny"
    assert notebooks.stale(nb) is None
    notebooks.store(nb, str(tmp_path / "stored.ipynb"))
    back = nbformat.read(str(tmp_path / "stored.ipynb"), as_version=4)
    assert notebooks.stale(back) is None
    assert [c.source for c in back.cells] == [
        c.source for c in nbformat.read(_path(name), as_version=4).cells]


@pytest.mark.parametrize("name", notebooks.NAMES)
def test_stored_outputs_come_from_the_stored_code(name):
    nb = nbformat.read(_path(name), as_version=4)
    assert notebooks.stale(nb) is None, notebooks.stale(nb)
    if not notebooks.has_outputs(nb):
        pytest.skip("stored without outputs: `python -m experiments.notebooks` stores them")
    assert nb.metadata[notebooks.RECORD]["config"] == "default"


def test_a_changed_code_cell_makes_stored_outputs_stale():
    nb = nbformat.read(_path("foresight_explained"), as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    for i, c in enumerate(code, 1):  # outputs as an executed notebook has them
        c.execution_count = i
        c.outputs = [nbformat.v4.new_output("stream", name="stdout", text=f"cell {i}\n")]
    nb.metadata.pop(notebooks.RECORD, None)  # the stored notebook may carry one
    assert "no record" in notebooks.stale(nb)
    nb.metadata[notebooks.RECORD] = {"config": "default",
                                     "source_sha256": notebooks.source_hash(nb)}
    assert notebooks.stale(nb) is None
    prose = copy.deepcopy(nb)
    next(c for c in prose.cells if c.cell_type == "markdown").source += "\nMore prose."
    assert notebooks.stale(prose) is None  # outputs do not depend on markdown
    edited = copy.deepcopy(nb)
    [c for c in edited.cells if c.cell_type == "code"][-1].source += "\nprint(1)"
    assert "changed" in notebooks.stale(edited)
    unrun = copy.deepcopy(nb)
    [c for c in unrun.cells if c.cell_type == "code"][0].execution_count = None
    assert "not executed" in notebooks.stale(unrun)
    bare = copy.deepcopy(nb)
    for c in bare.cells:
        if c.cell_type == "code":
            c.outputs = []
    assert "no outputs" in notebooks.stale(bare)


@pytest.mark.parametrize("args, message", [
    (["--tiny"], "--tiny outputs are not stored in notebooks/"),
    (["--names", "nope"], "unknown notebooks ['nope']"),
])
def test_command_refuses_bad_arguments(args, message, capsys):
    assert notebooks.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
