"""Seed 004's three tasks (§4, Fig. 10): where each detected object goes, and whether it got there.

The stations stand beside the belt within the tool's reach (|a - l| .. a + l = 0.05 .. 0.65 m from
the shoulder) and outside every view the camera takes of the belt; their surfaces are at the
belt's height, since the quill cannot reach the floor (tool tip at least ``b - h - d_max`` = 6 cm up).

* ``sort``: three open bins, one per class (transformer, sensor, wheel);
* ``stack``: a round base on which each structure is built from one object of every class,
  wheel at the bottom, transformer on it, sensor on top (the class decides the level);
* ``pack``: a tray of 3 x 4 cells, one row per class, filled column by column.

A destination is chosen from the *detected* class; an object is placed when it comes to rest
within the destination's tolerance (inside its bin; within ``stack_tol_m`` / ``cell_tol_m`` of
the stack's axis / cell centre, at the expected height), and sorted right when its true class is
the detected one.  Stations are emptied (objects parked) after every wave of objects.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.detection import objects as obj

TASKS = ("sort", "stack", "pack")
STACK_ORDER = ("wheel", "transformer", "sensor")  # bottom to top


@dataclass(frozen=True)
class Stations:
    """The layout of bins, stack base and tray (base frame, metres).

    :param surface_z_m: height of every station's floor (the belt's top).
    :param bins_xy: centre of the bin of each class, in ``objects.CLASSES`` order.
    :param bin_inner_m: inner side of a bin; :param bin_wall_m: wall height above the floor.
    :param stack_xy: the stack's axis; :param stack_radius_m: its base's radius.
    :param tray_xy: centre of the tray; :param cell_m: the cell pitch; rows along x, one per class.
    :param cols: cells per row.
    """

    surface_z_m: float = 0.10
    bins_xy: tuple = ((0.05, 0.45), (-0.20, 0.40), (-0.40, 0.22))
    bin_inner_m: float = 0.20
    bin_wall_m: float = 0.03
    stack_xy: tuple = (-0.45, -0.10)
    stack_radius_m: float = 0.06
    tray_xy: tuple = (0.0, -0.45)
    cell_m: float = 0.11
    cols: int = 4
    stack_tol_m: float = 0.02
    cell_tol_m: float = 0.025

    def cell_xy(self, row: int, col: int) -> np.ndarray:
        """Centre of tray cell (row = class, col): rows step along -y, columns along x."""
        x = self.tray_xy[0] + (col - (self.cols - 1) / 2.0) * self.cell_m
        y = self.tray_xy[1] + (1 - row) * self.cell_m
        return np.array([x, y])

    def xml(self) -> str:
        """Static MJCF of the stations (pedestals up to ``surface_z_m``; bins with walls; a tray with cell lines)."""
        z, out = self.surface_z_m, []
        col = ('0.75 0.35 0.30 1', '0.30 0.55 0.75 1', '0.45 0.65 0.35 1')
        half = self.bin_inner_m / 2
        for k, (x, y) in enumerate(self.bins_xy):
            out.append(f'<geom name="bin{k}_floor" type="box" size="{half + 0.01:.4f} {half + 0.01:.4f} {z / 2:.4f}" '
                       f'pos="{x:.4f} {y:.4f} {z / 2:.4f}" class="world" rgba="{col[k]}"/>')
            w, hz = 0.005, self.bin_wall_m / 2
            for j, (dx, dy, sx, sy) in enumerate(((half + w, 0, w, half + 2 * w), (-half - w, 0, w, half + 2 * w),
                                                  (0, half + w, half, w), (0, -half - w, half, w))):
                out.append(f'<geom name="bin{k}_wall{j}" type="box" size="{sx:.4f} {sy:.4f} {hz:.4f}" '
                           f'pos="{x + dx:.4f} {y + dy:.4f} {z + hz:.4f}" class="world" rgba="{col[k]}"/>')
        sx, sy = self.stack_xy
        out.append(f'<geom name="stack_base" type="cylinder" size="{self.stack_radius_m:.4f} {z / 2:.4f}" '
                   f'pos="{sx:.4f} {sy:.4f} {z / 2:.4f}" class="world" rgba="0.55 0.55 0.6 1"/>')
        tx, ty = self.tray_xy
        hx, hy = self.cols * self.cell_m / 2, 3 * self.cell_m / 2
        out.append(f'<geom name="tray" type="box" size="{hx:.4f} {hy:.4f} {z / 2:.4f}" pos="{tx:.4f} {ty:.4f} {z / 2:.4f}" '
                   f'class="world" rgba="0.62 0.58 0.5 1"/>')
        for i in range(1, self.cols):  # cell lines, visual only
            out.append(f'<geom type="box" size="0.002 {hy:.4f} 0.0005" pos="{tx - hx + i * self.cell_m:.4f} {ty:.4f} {z:.4f}" '
                       f'rgba="0.3 0.28 0.25 1" group="0"/>')
        for i in range(1, 3):
            out.append(f'<geom type="box" size="{hx:.4f} 0.002 0.0005" pos="{tx:.4f} {ty - hy + i * self.cell_m:.4f} {z:.4f}" '
                       f'rgba="0.3 0.28 0.25 1" group="0"/>')
        return "\n    ".join(out)


@dataclass
class Destination:
    """Where one picked object is to go: ``xy`` of its centre, ``surface_z`` it will stand on."""

    xy: np.ndarray
    surface_z: float
    label: int
    tol_m: float
    kind: str  # "bin", "stack", "cell"
    slot: int = 0

    @property
    def name(self) -> str:
        """``bin<class>.<place>``, ``stack<level>`` or ``cell<row>.<column>``."""
        if self.kind == "stack":
            return f"stack{self.slot}"
        per = 4  # places per bin, cells per row (Stations.cols)
        return f"{self.kind}{self.slot // per}.{self.slot % per}"


@dataclass
class TaskState:
    """What a task has placed in the current wave (reset by :meth:`new_wave`)."""

    task: str
    stations: Stations = field(default_factory=Stations)
    stack_top_z: float = 0.0
    stack_level: int = 0
    cells_used: list = field(default_factory=lambda: [0, 0, 0])

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise SurgkitError(f"unknown task {self.task!r}; choose one of {list(TASKS)}", field="--task")
        self.new_wave()

    def new_wave(self) -> None:
        self.stack_top_z = self.stations.surface_z_m
        self.stack_level = 0
        self.cells_used = [0, 0, 0]

    def wanted(self) -> list[int] | None:
        """Classes the task takes next (None: any). The stack takes one level's class at a time."""
        if self.task != "stack":
            return None
        if self.stack_level >= len(STACK_ORDER):
            return []
        return [obj.CLASSES.index(n) for n in STACK_ORDER[self.stack_level:]]

    def destination(self, label: int) -> Destination | None:
        """Where an object detected as class ``label`` goes now (None: nowhere left for it)."""
        st = self.stations
        if self.task == "sort":  # four places in each bin, so that objects do not land on one another
            slot = self.cells_used[label] % 4
            off = np.array([(-1) ** slot, (-1) ** (slot // 2)]) * st.bin_inner_m / 4
            return Destination(np.array(st.bins_xy[label], float) + off, st.surface_z_m, label,
                               st.bin_inner_m / 2 - 0.01, "bin", label * 4 + slot)
        if self.task == "stack":
            return Destination(np.array(st.stack_xy, float), self.stack_top_z, label, st.stack_tol_m, "stack",
                               self.stack_level)
        col = self.cells_used[label]
        if col >= st.cols:
            return None
        return Destination(st.cell_xy(label, col), st.surface_z_m, label, st.cell_tol_m, "cell", label * st.cols + col)

    def placed(self, dest: Destination, height_m: float) -> None:
        """Book an object put at ``dest`` (``height_m``: its estimated height, for the stack's next level)."""
        if dest.kind == "stack":
            self.stack_top_z = dest.surface_z + height_m
            # a stack level is its class: a wheel first, and so on; skipping a missing class moves up
            self.stack_level = STACK_ORDER.index(obj.CLASSES[dest.label]) + 1
        else:
            self.cells_used[dest.label] += 1


def judge(dest: Destination, centre: np.ndarray, bottom_z: float, bin_xy=None,
          support_z: float | None = None) -> tuple[bool, float]:
    """(placed?, horizontal error in m) of an object at rest with true ``centre`` and lowest point ``bottom_z``.

    :param bin_xy: the centre of a bin destination's bin.
    :param support_z: the true height it should stand on (for the stack: the top of the object
        placed before it); default the destination's surface.
    """
    err = float(np.linalg.norm(np.asarray(centre[:2]) - dest.xy))
    if dest.kind == "bin":  # anywhere inside the bin, standing on its floor
        inside = bool(np.all(np.abs(np.asarray(centre[:2]) - bin_xy) <= dest.tol_m))
        return inside and abs(bottom_z - dest.surface_z) < 0.03, err
    ref = dest.surface_z if support_z is None else support_z
    return err <= dest.tol_m and abs(bottom_z - ref) < 0.012, err
