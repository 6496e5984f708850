"""Frames streamed during simulated flights, as a COCO data set.

The paper evaluates its detector both on a test split and on the frames the
drone streamed while flying (60.8 mAP on RAW, 62.6 on JPEG), and its window mAP
runs over consecutive frames of a flight. This records the frames of lockstep
flights of the paper's experiment, in flight order, with the renderer's truth
boxes, in the same COCO layout as `ocu.sim.dataset`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2

from ocu.protocol import ObstacleClass
from ocu.sim.camera import Render
from ocu.sim.dataset import DatasetConfig, _annotate, write_coco
from ocu.sim.lockstep import RunConfig, run_lockstep
from ocu.sim.world import paper_scenario

#: Seeds of recorded flights start here: away from the experiment's 0..N.
FLIGHT_SEED0 = 100


def record_flights(
    out_dir: str | Path,
    runs: int = 2,
    k_values: Sequence[float] = (1.0, 1.5, 2.0),
    classes: Sequence[ObstacleClass] = (ObstacleClass.SHORT, ObstacleClass.LARGE),
    seed0: int = FLIGHT_SEED0,
) -> Path:
    """Flies every (class, k_vel, run) with the oracle and writes the frames;
    returns the annotations' path. Frames keep their flight order (ids)."""
    out = Path(out_dir)
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    cfg = DatasetConfig()
    images: list[dict] = []
    annotations: list[dict] = []
    flights = []
    for cls in classes:
        scenario = paper_scenario(cls)
        for k in k_values:
            for i in range(runs):
                flight = len(flights)
                first = len(images)

                def keep(render: Render, flight: int = flight) -> None:
                    image_id = len(images) + 1
                    name = f"flight{flight:03d}_{image_id:06d}.png"
                    cv2.imwrite(str(images_dir / name), render.image)
                    h, w = render.image.shape[:2]
                    images.append(
                        {
                            "id": image_id,
                            "file_name": name,
                            "width": w,
                            "height": h,
                            "flight": flight,
                        }
                    )
                    for a in _annotate(render, cfg):
                        annotations.append({"id": len(annotations) + 1, "image_id": image_id, **a})

                out_run = run_lockstep(
                    RunConfig(scenario=scenario, k_vel=k, seed=seed0 + i), on_frame=keep
                )
                flights.append(
                    {
                        "id": flight,
                        "class": cls.name.lower(),
                        "k_vel": k,
                        "seed": seed0 + i,
                        "first_image_id": first + 1,
                        "frames": len(images) - first,
                        "success": out_run.success,
                    }
                )
    info = {
        "description": "nanonav frames streamed during simulated flights (ocu.sim.flightset)",
        "flights": flights,
    }
    return write_coco(out, images, annotations, info)
