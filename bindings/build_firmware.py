"""cffi builder (API mode) for the drone's C: planner, state machine, protocol.

The extension `ocu._firmware` compiles the very same `firmware_app/*.c` files
that the Crazyflie build uses, so pytest, the simulator and the OCU run the
flying code. cffi's `cdef` runs no preprocessor, so the declarations are read
from the headers with their preprocessor lines removed; only `#define NAME
<integer>` constants are kept, which cdef understands.
"""

from __future__ import annotations

import re
from pathlib import Path

from cffi import FFI

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "firmware_app"
# Order matters: a header's types must be declared before their use.
HEADERS = ("planner.h", "nav_protocol.h", "sm.h")
SOURCES = ("planner.c", "nav_protocol.c", "sm.c")

_INT_DEFINE = re.compile(r"^#define\s+([A-Z_][A-Z0-9_]*)\s+(-?\d+)\s*(/\*.*\*/)?\s*$")


def cdef_from_header(text: str) -> str:
    """Declarations of one header in the subset of C that cffi's cdef reads."""
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)  # comments may span lines
    lines = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            match = _INT_DEFINE.match(stripped)
            if match:
                lines.append(f"#define {match.group(1)} {match.group(2)}")
            continue
        lines.append(line)
    return "\n".join(lines)


def make_ffibuilder(absolute_paths: bool = False) -> FFI:
    """setuptools wants sources relative to the project; cffi's own compile()
    runs in its tmpdir and needs them absolute."""
    ffi = FFI()
    for name in HEADERS:
        ffi.cdef(cdef_from_header((FIRMWARE / name).read_text()))
    ffi.set_source(
        "ocu._firmware",
        "\n".join(f'#include "{h}"' for h in HEADERS),
        sources=[
            str(FIRMWARE / s if absolute_paths else (FIRMWARE / s).relative_to(ROOT))
            for s in SOURCES
        ],
        include_dirs=[str(FIRMWARE)],
        # The firmware's language level and warnings; -Werror stays with the
        # ARM build (cffi's generated glue is not ours to keep warning-free).
        extra_compile_args=["-std=gnu11", "-Wall", "-Wdouble-promotion", "-fno-math-errno"],
        libraries=["m"],
    )
    return ffi


ffibuilder = make_ffibuilder()

if __name__ == "__main__":
    # Rebuild in place (ocu/_firmware*.so) after editing the C, without pip;
    # objects stay in build/ so none lands beside the firmware sources.
    import shutil

    built = Path(make_ffibuilder(absolute_paths=True).compile(tmpdir=str(ROOT / "build" / "cffi")))
    for stale in (ROOT / "ocu").glob("_firmware*.so"):
        stale.unlink()
    shutil.copy2(built, ROOT / "ocu" / built.name)
