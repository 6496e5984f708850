"""A cflib client beside the OCU on a FIL drone: the app's parameters in, the
firmware's log variables out, as cfclient would do beside a real drone.

`FirmwareClient` connects a full `cflib.crazyflie.Crazyflie` (with its TOC
downloads, cached under ``build/fil/cflib-cache``) to the bridge's radio port,
which serves several clients at once. It sets the `nanonav` PARAM values the
simulation asks for (the planner's margin and k_vel: on the drone they are
params, not code) and records LOG_VARIABLES to a CSV file in the run folder:
the thrust the controller asks for, the estimated height, the supervisor's
state bits and the app's own state and checks.

cflib's calls block; the client runs in a worker thread of its own.
"""

from __future__ import annotations

import csv
import logging
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ocu.sim.fil.bridge import enable_cflib_udp_resend

log = logging.getLogger(__name__)

#: What the run folder records, with cflib's type names.
LOG_VARIABLES: tuple[tuple[str, str], ...] = (
    ("stabilizer.thrust", "float"),
    ("stateEstimate.z", "float"),
    ("supervisor.info", "uint16_t"),
    ("nanonav.state", "uint8_t"),
    ("nanonav.checks", "uint8_t"),
)
#: The simulation's planner settings that the app takes as PARAM values.
# PlannerConfig field -> nanonav PARAM name (where they differ).
PARAMS_FROM_PLANNER = {
    "k_vel": "k_vel",
    "margin_px": "margin_px",
    "alpha": "alpha",
    "beta": "beta",
    "v_max": "v_max",
    "mode": "mode",
    "clearance_m": "clearance",
    "fence_x_min": "fence_x0",
    "fence_x_max": "fence_x1",
    "fence_y_min": "fence_y0",
    "fence_y_max": "fence_y1",
    "fence_m": "fence_m",
}
#: planner_config_t.keepout's four numbers per box, as the PARAMs name them.
KEEPOUT_PARAM_SUFFIXES = ("x0", "x1", "y0", "y1")


def app_params(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The nanonav PARAM values (names without the group) for the planner
    ``overrides`` the app takes: the fields of PARAMS_FROM_PLANNER, and the
    keep-out boxes in use as ko<k>_x0 .. ko<k>_y1 (an unused one is the
    app's default already). The rest stays the app's own."""
    out = {PARAMS_FROM_PLANNER[k]: v for k, v in overrides.items() if k in PARAMS_FROM_PLANNER}
    flat = tuple(overrides.get("keepout", ()))
    for k in range(len(flat) // 4):
        box = flat[4 * k : 4 * k + 4]
        if box[0] < box[1] and box[2] < box[3]:
            for suffix, value in zip(KEEPOUT_PARAM_SUFFIXES, box, strict=True):
                out[f"ko{k}_{suffix}"] = float(value)
    return out


CACHE_DIR = Path(__file__).resolve().parents[3] / "build" / "fil" / "cflib-cache"


class FirmwareClient:
    """See the module docstring; `connect()` then `close()`, from any thread."""

    def __init__(
        self,
        uri: str,
        csv_path: Path,
        params: Mapping[str, float] | None = None,
        *,
        period_ms: int = 50,
        cache_dir: Path = CACHE_DIR,
    ) -> None:
        self.uri = uri
        self.csv_path = Path(csv_path)
        # An integer PARAM (mode) must be sent as "1", not "1.0": cflib int()s it.
        self.params = {
            f"nanonav.{k}": v if isinstance(v, int) else float(v) for k, v in (params or {}).items()
        }
        self.period_ms = period_ms
        self.cache_dir = cache_dir
        self.rows = 0
        self._cf: Any = None
        self._log: Any = None
        self._file: Any = None
        self._writer: Any = None
        self._lock = threading.Lock()
        self._t0 = 0.0

    def connect(self, timeout_s: float = 20.0) -> None:
        """Connects, sets the params (confirmed by the firmware) and starts logging."""
        import cflib.crtp
        from cflib.crazyflie import Crazyflie
        from cflib.crazyflie.log import LogConfig

        cflib.crtp.init_drivers()
        enable_cflib_udp_resend()  # cf2 drops packets in its own socket queue
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        cf = Crazyflie(rw_cache=str(self.cache_dir))
        connected = threading.Event()
        failed: list[str] = []
        cf.fully_connected.add_callback(lambda _uri: connected.set())
        cf.connection_failed.add_callback(lambda _uri, msg: failed.append(msg))
        cf.open_link(self.uri)
        self._cf = cf
        deadline = time.monotonic() + timeout_s
        while not connected.wait(0.05):
            if failed or time.monotonic() > deadline:
                self.close()
                raise ConnectionError(
                    f"cflib could not connect to {self.uri}: {failed[0] if failed else 'timeout'}"
                )
        self._set_params(deadline)
        self._file = self.csv_path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(["t_s", "firmware_ms", *[name for name, _ in LOG_VARIABLES]])
        self._t0 = time.monotonic()
        conf = LogConfig("nanonav_fil", self.period_ms)
        for name, kind in LOG_VARIABLES:
            conf.add_variable(name, kind)
        cf.log.add_config(conf)
        conf.data_received_cb.add_callback(self._on_data)
        conf.start()
        self._log = conf
        log.info("firmware log client on %s: %s", self.uri, self.csv_path.name)

    def _set_params(self, deadline: float) -> None:
        confirmed: dict[str, float] = {}
        done = threading.Event()

        def updated(name: str, value: str) -> None:
            confirmed[name] = float(value)
            if all(n in confirmed and abs(confirmed[n] - v) < 1e-4 for n, v in self.params.items()):
                done.set()

        if not self.params:
            return
        for name in self.params:
            group, var = name.split(".")
            self._cf.param.add_update_callback(group=group, name=var, cb=updated)
        for name, value in self.params.items():
            self._cf.param.set_value(name, repr(value))
        if not done.wait(max(deadline - time.monotonic(), 0.1)):
            raise ConnectionError(f"the firmware did not confirm {self.params} ({confirmed})")
        log.info("firmware params set: %s", self.params)

    def _on_data(self, timestamp: int, data: dict[str, Any], _conf: Any) -> None:
        with self._lock:
            if self._writer is None:
                return
            row = [f"{time.monotonic() - self._t0:.3f}", timestamp]
            self._writer.writerow(row + [data.get(name) for name, _ in LOG_VARIABLES])
            self.rows += 1

    def close(self) -> None:
        with self._lock:
            writer_file, self._file, self._writer = self._file, None, None
        if self._log is not None:
            try:
                self._log.stop()
            except Exception:  # the link may be gone already
                log.debug("log config stop failed", exc_info=True)
            self._log = None
        if self._cf is not None:
            self._cf.close_link()
            self._cf = None
        if writer_file is not None:
            writer_file.close()


__all__ = ["LOG_VARIABLES", "FirmwareClient"]
