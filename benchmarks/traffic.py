"""The bytes a compiled program's kernels move, read from its optimised HLO.

Each instruction of the entry computation that runs as a kernel (a fusion, a custom call such
as cuDNN's convolutions or a Pallas kernel, a copy, ...) reads all its operands, and its outputs
are written once where another kernel reads them or the program returns them (a custom call's
scratch, which no instruction reads, is not counted). ``parameter``, ``constant``, ``bitcast``,
``tuple`` and ``get-tuple-element`` move nothing: they name arrays other instructions hold.
So, with ``bytes(v)`` the size of array ``v``:

    read    = sum over kernels k, over operands v of k: bytes(v)
    written = sum over kernel outputs v read by a kernel or returned: bytes(v)

An operand read by two kernels counts twice: this is the traffic if no kernel finds another's
data in a cache, the time it takes at a card's peak bandwidth a floor for those kernels. XLA's
own cost analysis (``Compiled.cost_analysis()['bytes accessed']``) cannot stand in: on a GPU it
leaves custom calls out, cuDNN's convolutions among them (performance log, entry 44).
Programs with a ``while`` or ``conditional`` are refused: how often their bodies run is not in
the text.

    python -m benchmarks.traffic HLO.txt     # per kernel and in all, from Compiled.as_text()
"""
from __future__ import annotations

import argparse
import math
import re

DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4,
               "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}
ALIASES = ("parameter", "constant", "bitcast", "tuple", "get-tuple-element")
LOOPS = ("while", "conditional")
_ARRAY = re.compile(r"\b(" + "|".join(DTYPE_BYTES) + r")\[([\d,]*)\]")


def _arrays(shape: str) -> list[int]:
    """The bytes of each array of an HLO shape (a tuple's elements in order)."""
    return [DTYPE_BYTES[d] * math.prod(int(n) for n in dims.split(",") if n)
            for d, dims in _ARRAY.findall(shape)]


def _closing(text: str, start: int) -> int:
    """The index of the bracket closing the one at ``text[start]``."""
    depth = 0
    for i in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        if depth == 0:
            return i
    raise ValueError(f"unbalanced brackets in HLO line: {text[:80]!r}")


def instructions(hlo: str) -> list[dict]:
    """The entry computation's instructions: ``{'name', 'op', 'arrays' (bytes of each output
    array), 'operands' (names), 'index' (get-tuple-element's), 'root'}``."""
    lines, inside = [], False
    for line in hlo.splitlines():
        if line.startswith("ENTRY"):
            inside = True
        elif inside and line.startswith("}"):
            break
        elif inside and " = " in line:
            lines.append(line.strip())
    if not inside:
        raise ValueError("no ENTRY computation in the HLO text")
    out = []
    for line in lines:
        root = line.startswith("ROOT ")
        name, rest = line.removeprefix("ROOT ").split(" = ", 1)
        if rest.startswith("("):
            end = _closing(rest, 0)
            shape, rest = rest[:end + 1], rest[end + 2:]
        else:
            shape, rest = rest.split(" ", 1)
        op, args = rest.split("(", 1)
        args = args[:_closing("(" + args, 0) - 1]
        index = re.search(r"\bindex=(\d+)", rest)
        out.append({"name": name.lstrip("%"), "op": op, "arrays": _arrays(shape),
                    "operands": re.findall(r"%([\w.\-]+)", args), "root": root,
                    "index": int(index.group(1)) if index else None})
    return out


def program_bytes(hlo: str) -> dict:
    """``{'read', 'written', 'total', 'kernels': [{'name', 'op', 'read', 'written'}]}`` in
    bytes, for the optimised HLO text of a program without loops (module docstring)."""
    insts = instructions(hlo)
    loops = [i["name"] for i in insts if i["op"] in LOOPS]
    if loops:
        raise ValueError(f"the program has a loop ({loops[0]}): its trips are not in the text")
    held = {}  # name -> the arrays it names: [(producing instruction, element, bytes)]
    kernels = []
    for i in insts:
        if i["op"] in ("bitcast", "tuple"):
            held[i["name"]] = [a for o in i["operands"] for a in held[o]]
        elif i["op"] == "get-tuple-element":
            held[i["name"]] = [held[i["operands"][0]][i["index"]]]
        else:
            held[i["name"]] = [(i["name"], e, b) for e, b in enumerate(i["arrays"])]
            if i["op"] not in ALIASES:
                kernels.append(i)
    used = {a for k in kernels for o in k["operands"] for a in held[o]}
    used |= {a for i in insts if i["root"] for a in held[i["name"]]}
    names = {k["name"] for k in kernels}
    rows = [{"name": k["name"], "op": k["op"],
             "read": sum(b for o in k["operands"] for _, _, b in held[o]),
             "written": sum(b for src, _, b in used if src == k["name"])} for k in kernels]
    read = sum(r["read"] for r in rows)
    written = sum(b for src, _, b in used if src in names)
    return {"read": read, "written": written, "total": read + written, "kernels": rows}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.traffic",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("hlo", help="a compiled program's optimised HLO text (Compiled.as_text())")
    args = p.parse_args(argv)
    try:
        with open(args.hlo) as f:
            res = program_bytes(f.read())
    except (OSError, ValueError) as e:
        p.error(str(e))
    print("| kernel | op | MB read | MB written |\n| --- | --- | ---: | ---: |")
    for r in res["kernels"]:
        print(f"| {r['name']} | {r['op']} | {r['read'] / 1e6:.1f} | {r['written'] / 1e6:.1f} |")
    print(f"| all | | {res['read'] / 1e6:.1f} | {res['written'] / 1e6:.1f} |\n\n"
          f"{res['total'] / 1e6:.1f} MB in all")


if __name__ == "__main__":
    main()
