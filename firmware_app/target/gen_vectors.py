#!/usr/bin/env python3
"""Write planner vectors (JSON) as a C table for target/replay.c.

    gen_vectors.py path/to/vectors.json build/gen/NAME_vectors.c [NAME]

NAME (default paper) names the table, vec_table_NAME. The paper mode's
vectors call planner_observe_none / planner_observe_box / planner_step
("none", "box", "step"); the guard mode's call planner_record_pose /
planner_observe / planner_tick ("pose", "observe", "tick", with the times in
"t"). Standard library only: it runs inside `make` on a bare machine. The
layout is target/vectors.h; a vector this script does not understand stops
the build.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

# planner_config_t in field order, the bit order of vec_scenario_t.cfg_mask
# (VEC_CONFIG_FIELDS in target/vectors.h), with each field's C type.
CONFIG_FIELDS = (
    ("k_vel", "float"),
    ("alpha", "float"),
    ("beta", "float"),
    ("v_max", "float"),
    ("yaw_rate_max", "float"),
    ("dt", "float"),
    ("margin_px", "float"),
    ("risk_min", "float"),
    ("risk_max", "float"),
    ("target_radius", "float"),
    ("mode", "int"),
    ("focal_px", "float"),
    ("class_width", "classes"),
    ("class_depth", "classes"),
    ("class_height", "classes"),
    ("clearance_m", "float"),
    ("gate_m", "float"),
    ("k_stop", "float"),
    ("memory_ms", "uint"),
    ("release_ms", "uint"),
    ("forget_frames", "uint"),
    ("new_score", "float"),
    ("fence_x_min", "float"),
    ("fence_x_max", "float"),
    ("fence_y_min", "float"),
    ("fence_y_max", "float"),
    ("fence_m", "float"),
    ("keepout", "keepouts"),
)
CONFIG_NAMES = tuple(name for name, _ in CONFIG_FIELDS)
PAPER_FIELDS = 10  # a positional config lists the paper mode's fields only
CLASSES = 4  # PLANNER_CLASSES
KEEPOUT_FLOATS = 4 * 8  # 4 * PLANNER_KEEPOUTS
ARRAY_LENGTHS = {"classes": CLASSES, "keepouts": KEEPOUT_FLOATS}
FLOAT_FIELDS = ("v_forward", "yaw_rate", "safety", "v_rep", "risk", "psi_r", "psi_rep")
INT_FIELDS = ("waypoint_index", "event", "done")
# Per op: the C enumerator, the number of float args, and whether it takes a
# time, a class, an expected status and expected outputs.
OPS = {
    "none": ("VEC_OP_NONE", 0, False, False, False, False),
    "box": ("VEC_OP_BOX", 5, False, False, False, False),
    "step": ("VEC_OP_STEP", 3, False, False, False, True),
    "pose": ("VEC_OP_POSE", 3, True, False, False, False),
    "observe": ("VEC_OP_OBSERVE", 7, True, True, True, False),
    "tick": ("VEC_OP_TICK", 3, True, False, True, True),
}
MAX_WAYPOINTS = 16  # PLANNER_MAX_WAYPOINTS


class VectorError(ValueError):
    pass


def c_float(value: object, where: str) -> str:
    """A float literal that survives -Wdouble-promotion (always f-suffixed)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise VectorError(f"{where}: {value!r} is not a number")
    v = float(value)
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    text = repr(v)
    if "e" not in text and "." not in text:
        text += ".0"
    return text + "f"


def c_int(value: object, where: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int):
        raise VectorError(f"{where}: {value!r} is not an integer")
    return str(value)


def c_uint32(value: object, where: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 1 << 32:
        raise VectorError(f"{where}: {value!r} is not a uint32")
    return f"{value}u"


def c_config_value(kind: str, value: object, where: str) -> str:
    if kind == "float":
        return c_float(value, where)
    if kind == "int":
        return c_int(value, where)
    if kind == "uint":
        return c_uint32(value, where)
    n = ARRAY_LENGTHS[kind]
    if not isinstance(value, list) or len(value) != n:
        raise VectorError(f"{where}: {value!r} is not a list of {n} numbers")
    return "{" + ", ".join(c_float(v, where) for v in value) + "}"


def config_c(config: object, where: str) -> tuple[str, int]:
    """The designated initialisers of the fields given, and their mask."""
    if isinstance(config, list):  # positional: the paper mode's fields in order
        if len(config) != PAPER_FIELDS:
            raise VectorError(f"{where}: config has {len(config)} values, not {PAPER_FIELDS}")
        config = dict(zip(CONFIG_NAMES, config, strict=False))
    if not isinstance(config, dict):
        raise VectorError(f"{where}: config is neither a list nor an object")
    unknown = set(config) - set(CONFIG_NAMES)
    if unknown:
        raise VectorError(f"{where}: unknown config fields {sorted(unknown)}")
    mask = sum(1 << k for k, name in enumerate(CONFIG_NAMES) if name in config)
    cfg = ", ".join(
        f".{name} = {c_config_value(kind, config[name], f'{where} config.{name}')}"
        for name, kind in CONFIG_FIELDS
        if name in config
    )
    return cfg, mask


def call_c(name: str, call: dict, where: str) -> tuple[list[str], str]:
    """The C initialiser of one call, and the arrays it needs first."""
    op = call.get("op")
    if op not in OPS:
        raise VectorError(f"{where}: unknown op {op!r}")
    enum, nargs, timed, classed, status, outputs = OPS[op]
    args = call.get("args", [])
    if len(args) != nargs:
        raise VectorError(f"{where}: {op} takes {nargs} args, got {len(args)}")
    lines: list[str] = []
    fields = [f".op = {enum}"]
    if timed:
        fields.append(f".t_ms = {c_uint32(call.get('t'), f'{where} t')}")
    if classed:
        fields.append(f".cls = {c_int(call.get('cls'), f'{where} cls')}")
    if status:
        fields.append(f".rc = {c_int(call.get('rc'), f'{where} rc')}")
    if args:
        fields.append(".args = {" + ", ".join(c_float(a, where) for a in args) + "}")
    if outputs:
        exp = call.get("expect")
        if not isinstance(exp, dict):
            raise VectorError(f"{where}: {op} needs expect")
        missing = set(FLOAT_FIELDS + INT_FIELDS) - set(exp)
        if missing:
            raise VectorError(f"{where}: expect lacks {sorted(missing)}")
        parts = [f".{k} = {c_float(exp[k], f'{where} {k}')}" for k in FLOAT_FIELDS]
        parts += [f".{k} = {c_int(exp[k], f'{where} {k}')}" for k in INT_FIELDS]
        fields.append(".expect = {" + ", ".join(parts) + "}")
    if "discs" in call:
        discs = call["discs"]
        if op not in ("observe", "tick") or not isinstance(discs, list):
            raise VectorError(f"{where}: discs only after observe or tick, as a list")
        # Their number is the replay's to check, against PLANNER_MEMORY_SLOTS.
        if any(not isinstance(d, list) or len(d) != 3 for d in discs):
            raise VectorError(f"{where}: each disc must be [x, y, radius]")
        if discs:
            body = ", ".join(c_float(v, f"{where} discs") for d in discs for v in d)
            lines.append(f"static const float {name}[] = {{{body}}};")
            fields.append(f".discs = {name}")
        fields.append(f".disc_count = {len(discs)}, .check_discs = 1")
    return lines, "  {" + ", ".join(fields) + "},"


def scenario_c(i: int, sc: dict) -> tuple[list[str], str]:
    where = f"scenario {i}"
    lines: list[str] = []
    cfg, mask = config_c(sc.get("config", {}), where)

    wps = sc.get("waypoints", [])
    if len(wps) % 2 or len(wps) > 2 * MAX_WAYPOINTS:
        raise VectorError(f"{where}: {len(wps)} waypoint values")
    if wps:
        body = ", ".join(c_float(v, f"{where} waypoints") for v in wps)
        lines.append(f"static const float wp{i}[] = {{{body}}};")

    calls = []
    for j, call in enumerate(sc["calls"]):
        arrays, init = call_c(f"discs{i}_{j}", call, f"{where} call {j}")
        lines.extend(arrays)
        calls.append(init)
    lines.append(f"static const vec_call_t calls{i}[] = {{")
    lines.extend(calls)
    lines.append("};")

    entry = (
        f"  {{.config = {{{cfg}}}, .cfg_mask = 0x{mask:x}u, "
        f".waypoints = {f'wp{i}' if wps else '0'}, .waypoint_count = {len(wps) // 2}, "
        f".calls = calls{i}, .call_count = {len(calls)}}},"
    )
    return lines, entry


def generate(data: dict, source: str, name: str = "paper") -> str:
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise VectorError(f"table name {name!r} is not a C identifier")
    scenarios = data["scenarios"] if isinstance(data, dict) else data
    if not scenarios:
        raise VectorError("no scenarios")
    out = [
        f"/* Generated by target/gen_vectors.py from {source}; do not edit. */",
        "#include <math.h>",
        '#include "vectors.h"',
        "",
    ]
    entries = []
    for i, sc in enumerate(scenarios):
        lines, entry = scenario_c(i, sc)
        out.extend(lines)
        out.append("")
        entries.append(entry)
    out.append("static const vec_scenario_t scenarios[] = {")
    out.extend(entries)
    out.append("};")
    out.append(f'const vec_table_t vec_table_{name} = {{"{name}", scenarios, {len(entries)}}};')
    return "\n".join(out) + "\n"


def main(argv: list[str]) -> int:
    if len(argv) not in (3, 4):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    src, dst = Path(argv[1]), Path(argv[2])
    name = argv[3] if len(argv) == 4 else "paper"
    try:
        data = json.loads(src.read_text())
        text = generate(data, src.name, name)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"gen_vectors.py: {src}: {exc}", file=sys.stderr)
        return 1
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(dst)  # never leave a half-written table for make to trust
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
