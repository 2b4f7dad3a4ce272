"""benchmarks.traffic: the bytes a program's kernels move, on hand-counted HLO."""
import os

import jax
import jax.numpy as jnp
import pytest

from benchmarks import traffic

# a parameter read by two kernels; a custom call whose second output (scratch) nobody reads;
# a bitcast and a get-tuple-element naming arrays; a root tuple returning a kernel's output
# and a parameter
HLO = """HloModule m

%fused (p: f32[10]) -> f32[10] {
  %p = f32[10]{0} parameter(0)
  ROOT %n = f32[10]{0} negate(%p)
}

ENTRY %main (x: f32[10], y: u8[4,2]) -> (f32[10], f32[2,5], u8[4,2]) {
  %x = f32[10]{0} parameter(0)
  %y = u8[4,2]{1,0} parameter(1)
  %neg = f32[10]{0} fusion(%x), kind=kLoop, calls=%fused
  %cc = (f32[10]{0}, u8[1000]{0}) custom-call(%neg, %x, %y), custom_call_target="k"
  %g = f32[10]{0} get-tuple-element(%cc), index=0
  %b = f32[2,5]{1,0} bitcast(%g)
  %add = f32[10]{0} add(%x, %neg)
  ROOT %t = (f32[10]{0}, f32[2,5]{1,0}, u8[4,2]{1,0}) tuple(%add, %b, %y)
}
"""


def test_program_bytes_counts_reads_per_kernel_and_each_used_output_once():
    res = traffic.program_bytes(HLO)
    rows = {r["name"]: (r["op"], r["read"], r["written"]) for r in res["kernels"]}
    # neg: reads x (40), written once though two kernels read it; cc: reads neg, x, y
    # (40 + 40 + 8), its scratch unread; add: reads x and neg; the root returns add and cc's
    # first output (the parameter y it returns is no kernel's write)
    assert rows == {"neg": ("fusion", 40, 40), "cc": ("custom-call", 88, 40),
                    "add": ("add", 80, 40)}
    assert (res["read"], res["written"], res["total"]) == (208, 120, 328)


# a nested tuple picked by index 1, operands printed with their shapes (a tuple's
# /*index=k*/ comments among them), a constant, a scalar and a bounded dimension
_T = ", ".join(["f32[10]{0}"] * 5 + ["/*index=5*/f32[10]{0}", "s8[4]{0}"])  # a 7-tuple's shape
_K = "((f32[10]{0}, f32[20]{0}), f32[<=30]{0})"
NESTED = "\n".join([
    "ENTRY %main (x: f32[10], s: s8[4]) -> f32[30] {",
    "  %x = f32[10]{0} parameter(0)",
    "  %s = s8[4]{0} parameter(1)",
    "  %c = f32[] constant(2)",
    f"  %k = {_K} custom-call(f32[10]{{0}} %x, f32[] %c)",
    f"  %t = ({_T}) tuple(" + ", ".join(["f32[10]{0} %x"] * 5
                                      + ["/*index=5*/f32[10]{0} %x", "s8[4]{0} %s"]) + ")",
    f"  %g = f32[<=30]{{0}} get-tuple-element({_K} %k), index=1",
    f"  %in = (f32[10]{{0}}, f32[20]{{0}}) get-tuple-element({_K} %k), index=0",
    "  %h = f32[20]{0} get-tuple-element((f32[10]{0}, f32[20]{0}) %in), index=1",
    f"  %u = s8[4]{{0}} get-tuple-element(({_T}) %t), index=6",
    "  ROOT %r = f32[30]{0} fusion(f32[<=30]{0} %g, f32[20]{0} %h, s8[4]{0} %u), kind=kLoop, "
    "calls=%f",
    "}", ""])


def test_nested_tuples_shapes_in_operand_lists_and_unknown_types():
    rows = {r["name"]: (r["read"], r["written"])
            for r in traffic.program_bytes(NESTED)["kernels"]}
    # k reads x and the scalar; of its outputs the fusion reads f32[<=30] and f32[20], and
    # the tuple's element 6 (s, 4 bytes; element 5, named in the operand's shape, is x)
    assert rows == {"k": (44, 200), "r": (204, 120)}
    assert traffic.shape_tree("(f32[2,3]{1,0}, (u4[4], token[]))") == [24, [2, 0]]
    with pytest.raises(ValueError, match="unknown HLO shape"):
        traffic.shape_tree("q7[3]{0}")


def test_a_saved_gpu_program_kernel_by_kernel():
    """The float32 encoder at batch 4096 compiled on an H200 (results/bench): the image read as
    uint8 and written as float32, then each cuDNN convolution reads its input and writes its
    output, counted by hand from the shapes."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        "results", "bench", "encoder_hlo_h200_2026-12-24.txt")
    with open(path) as f:
        res = traffic.program_bytes(f.read())
    conv = {r["name"]: r for r in res["kernels"] if r["op"] == "custom-call"}
    image, a1, a2, a3 = (4096 * n for n in (64 * 64 * 3, 32 * 32 * 16 * 4, 16 * 16 * 32 * 4,
                                            8 * 8 * 64 * 4))
    assert [r["written"] for r in conv.values()] == [a1, a2, a3]
    assert [r["read"] for r in conv.values()] == [
        4 * image + (16 + 16 * 48) * 4, a1 + (32 + 32 * 256) * 4, a2 + (64 + 64 * 512) * 4]
    assert res["kernels"][0]["read"] == image and res["kernels"][0]["written"] == 4 * image
    assert res["total"] == 1_396_549_104


def test_a_compiled_program_and_the_refusals(tmp_path, capsys):
    a = jnp.zeros(1000, jnp.float32)
    text = jax.jit(lambda a, b: a + b).lower(a, a).compile().as_text()
    assert traffic.program_bytes(text)["total"] == 12000  # 2 x 4000 read, 4000 written
    loop = jax.jit(lambda a: jax.lax.fori_loop(0, 3, lambda i, v: jnp.sin(v) + i, a))
    with pytest.raises(traffic.Uncounted, match="has a while"):
        traffic.program_bytes(loop.lower(a).compile().as_text())
    for op in ("conditional", "call", "copy-start", "all-reduce-done"):
        with pytest.raises(traffic.Uncounted, match=f"has a {op}"):
            traffic.program_bytes(HLO.replace("add(%x, %neg)", f"{op}(%x, %neg)"))
    with pytest.raises(ValueError, match="no ENTRY"):
        traffic.program_bytes("HloModule m\n")
    f = tmp_path / "hlo.txt"
    f.write_text(HLO.replace("[10]", "[250000]"))
    traffic.main([str(f)])
    out = capsys.readouterr().out
    # 1 MB arrays: neg reads x and is read; cc reads neg, x and y (8 bytes)
    assert "| neg | fusion | 1.0 | 1.0 |" in out and "| cc | custom-call | 2.0 | 1.0 |" in out
    assert "| all | | 5.0 | 3.0 |" in out and out.rstrip().endswith("8.0 MB in all")
    for bad, msg in ((str(tmp_path / "none.txt"), "No such file"),
                     (str(tmp_path), "Is a directory")):
        with pytest.raises(SystemExit):
            traffic.main([bad])
        assert msg in capsys.readouterr().err
