"""benchmarks.traffic: the bytes a program's kernels move, on hand-counted HLO."""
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


def test_a_compiled_program_and_the_refusals(tmp_path, capsys):
    a = jnp.zeros(1000, jnp.float32)
    text = jax.jit(lambda a, b: a + b).lower(a, a).compile().as_text()
    assert traffic.program_bytes(text)["total"] == 12000  # 2 x 4000 read, 4000 written
    loop = jax.jit(lambda a: jax.lax.fori_loop(0, 3, lambda i, v: jnp.sin(v) + i, a))
    with pytest.raises(ValueError, match="has a loop"):
        traffic.program_bytes(loop.lower(a).compile().as_text())
    with pytest.raises(ValueError, match="no ENTRY"):
        traffic.program_bytes("HloModule m\n")
    f = tmp_path / "hlo.txt"
    f.write_text(HLO)
    traffic.main([str(f)])
    out = capsys.readouterr().out
    assert "| cc | custom-call | 0.0 | 0.0 |" in out and out.rstrip().endswith("0.0 MB in all")
    for bad, msg in ((str(tmp_path / "none.txt"), "No such file"),
                     (str(tmp_path), "Is a directory")):
        with pytest.raises(SystemExit):
            traffic.main([bad])
        assert msg in capsys.readouterr().err
