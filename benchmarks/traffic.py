"""The bytes a compiled program's kernels move, read from its optimised HLO.

Each instruction of the entry computation that runs as a kernel (a fusion, a custom call such
as cuDNN's convolutions or a Pallas kernel, a copy, ...) reads all its operands, and its outputs
are written once where another kernel reads them or the program returns them (a custom call's
scratch, which no instruction reads, is not counted unless the program returns it).
``parameter``, ``constant``, ``bitcast``, ``tuple`` and ``get-tuple-element`` move nothing:
they name arrays other instructions hold.
So, with ``bytes(v)`` the size of array ``v``:

    read    = sum over kernels k, over operands v of k: bytes(v)   (``add(x, x)`` reads x twice)
    written = sum over kernel outputs v read by a kernel or returned: bytes(v)

This is the traffic of kernels that stream every operand whole, none finding another's data in
a cache; at a card's peak bandwidth, the time such kernels cannot go under. A kernel that reads
part of an operand (a slice, a gather, an in-place dynamic-update-slice) is charged all of it,
so for such kernels the count is not a floor; convolutions and element-wise fusions read their
operands whole. XLA's own cost analysis (``Compiled.cost_analysis()['bytes accessed']``) equals
this count on the CPU but cannot stand in on a GPU: there it leaves custom calls out, cuDNN's
convolutions among them (performance log, entry 44). What the text does not say is refused
(`Uncounted`): how often a ``while`` or ``conditional`` body runs, what a ``call`` (e.g. a
command buffer) or an asynchronous pair moves inside.

    python -m benchmarks.traffic HLO.txt     # per kernel and in all, from Compiled.as_text()
"""
from __future__ import annotations

import argparse
import math
import re

# bytes per element; 4-bit types are half a byte
DTYPE_BYTES = {"pred": 1, "s4": 0.5, "u4": 0.5, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2,
               "bf16": 2, "s32": 4, "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8,
               "c128": 16, "f8e4m3fn": 1, "f8e4m3fnuz": 1, "f8e4m3b11fnuz": 1, "f8e5m2": 1,
               "f8e5m2fnuz": 1, "f8e8m0fnu": 1, "token": 0}
ALIASES = ("parameter", "constant", "bitcast", "tuple", "get-tuple-element")
UNCOUNTED = ("while", "conditional", "call")


class Uncounted(ValueError):
    """The program has an instruction whose traffic its text does not give."""


def _closing(text: str, start: int) -> int:
    """The index of the bracket closing the one at ``text[start]``."""
    depth = 0
    for i in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        if depth == 0:
            return i
    raise ValueError(f"unbalanced brackets in HLO: {text[:80]!r}")


def shape_tree(shape: str):
    """An HLO shape as bytes (an array) or a list of subtrees (a tuple, nested as written)."""
    shape = shape.strip()
    if shape.startswith("("):
        inner, parts, depth, start = shape[1:_closing(shape, 0)], [], 0, 0
        for i, ch in enumerate(inner):  # split at the commas outside (), [] (dims), {} (layout)
            depth += 1 if ch in "([{" else -1 if ch in ")]}" else 0
            if ch == "," and depth == 0:
                parts.append(inner[start:i])
                start = i + 1
        parts.append(inner[start:])
        return [shape_tree(p) for p in parts if p.strip()]
    m = re.match(r"([a-z][a-z0-9]*)\[([^\]]*)\]", shape.removeprefix("/*").split("*/")[-1]
                 .strip())
    if not m or m.group(1) not in DTYPE_BYTES:
        raise ValueError(f"unknown HLO shape {shape[:40]!r}")
    dims = [int(d.removeprefix("<=")) for d in m.group(2).split(",") if d]
    return DTYPE_BYTES[m.group(1)] * math.prod(dims)


def instructions(hlo: str) -> list[dict]:
    """The entry computation's instructions: ``{'name', 'op', 'shape' (`shape_tree`),
    'operands' (names), 'index' (get-tuple-element's), 'root'}``."""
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
        op, tail = rest.split("(", 1)
        end = _closing("(" + tail, 0) - 1
        attrs = tail[end + 1:]  # after the operands: an operand's /*index=k*/ is not this
        index = re.search(r"\bindex=(\d+)", attrs)
        out.append({"name": name.lstrip("%"), "op": op, "shape": shape_tree(shape),
                    "operands": re.findall(r"%([\w.\-]+)", tail[:end]), "root": root,
                    "index": int(index.group(1)) if index else None})
    return out


def _leaves(tree) -> list:
    return [a for t in tree for a in _leaves(t)] if isinstance(tree, list) else [tree]


def _label(tree, src: str, path=()):
    """``tree`` with each array replaced by ``(src, path, bytes)``."""
    if isinstance(tree, list):
        return [_label(t, src, path + (k,)) for k, t in enumerate(tree)]
    return (src, path, tree)


def program_bytes(hlo: str) -> dict:
    """``{'read', 'written', 'total', 'kernels': [{'name', 'op', 'read', 'written'}]}`` in
    bytes, for the optimised HLO text of a program (module docstring); `Uncounted` where the
    text does not give the traffic."""
    insts = instructions(hlo)
    for i in insts:
        if i["op"] in UNCOUNTED or i["op"].endswith(("-start", "-update", "-done")):
            raise Uncounted(f"the program has a {i['op']} ({i['name']}): what it moves is not "
                            "in the text")
    held = {}  # name -> the arrays it names, as its shape's tree of (producer, path, bytes)
    kernels = []
    for i in insts:
        if i["op"] == "bitcast":
            held[i["name"]] = held[i["operands"][0]]
        elif i["op"] == "tuple":
            held[i["name"]] = [held[o] for o in i["operands"]]
        elif i["op"] == "get-tuple-element":
            held[i["name"]] = held[i["operands"][0]][i["index"]]
        else:
            held[i["name"]] = _label(i["shape"], i["name"])
            if i["op"] not in ALIASES:
                kernels.append(i)
    used = {a for k in kernels for o in k["operands"] for a in _leaves(held[o])}
    used |= {a for i in insts if i["root"] for a in _leaves(held[i["name"]])}
    names = {k["name"] for k in kernels}
    rows = [{"name": k["name"], "op": k["op"],
             "read": sum(b for o in k["operands"] for _, _, b in _leaves(held[o])),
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
