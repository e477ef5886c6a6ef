"""PointMaze geometry: the mazes, cell <-> xy, shortest paths over the cell grid, and the waypoint controller.

Pure numpy (no simulator), shared by the collector (:mod:`lerobot_gralp.data.pointmaze`), the eval env
(:mod:`lerobot_gralp.envs.pointmaze_env`) and the stitching check, so all three agree on what a cell, a path
and a path length are.

The maps are gymnasium-robotics' ``U_MAZE``, ``MEDIUM_MAZE`` and ``LARGE_MAZE`` (``1`` = wall), with its
coordinates: cell ``(row, col)`` has its centre at ``x = (col + 0.5) - width / 2``,
``y = length / 2 - (row + 0.5)`` (``maze_size_scaling`` = 1, as in every ``PointMaze_*-v3``). The fixed
evaluation goal of each maze is D4RL maze2d's (the ``G`` of D4RL's maze strings: ``umaze`` cell (1, 1), one end
of the U; ``medium`` cell (6, 6); ``large`` cell (7, 9)).

Path lengths are counted in cell moves (4-connected, breadth-first search): the distance of a cell to itself
is 0, to a free neighbour 1.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

Cell = tuple[int, int]

_U_MAZE = ((1, 1, 1, 1, 1), (1, 0, 0, 0, 1), (1, 1, 1, 0, 1), (1, 0, 0, 0, 1), (1, 1, 1, 1, 1))
_MEDIUM_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1),
    (1, 0, 0, 1, 1, 0, 0, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, 1, 0, 0, 0, 1, 1, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, 0, 1, 0, 0, 1, 0, 1),
    (1, 0, 0, 0, 1, 0, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1),
)
_LARGE_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
    (1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1),
    (1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1),
    (1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1),
    (1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1),
    (1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1),
    (1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1),
    (1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
)


@dataclass(frozen=True)
class Maze:
    """One maze: its map, gymnasium-robotics id, fixed evaluation goal and default horizons."""

    name: str
    grid: tuple[tuple[int, ...], ...]
    gym_id: str
    goal_cell: Cell
    #: gymnasium-robotics' ``max_episode_steps`` of the id: the eval horizon
    episode_length: int
    #: default longest goal-to-goal segment of the collector, in cell moves (see :func:`evaluation_starts`)
    max_segment: int

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.grid), len(self.grid[0])

    def is_free(self, cell: Cell) -> bool:
        r, c = cell
        return 0 <= r < self.shape[0] and 0 <= c < self.shape[1] and self.grid[r][c] == 0

    @property
    def free_cells(self) -> list[Cell]:
        return [(r, c) for r in range(self.shape[0]) for c in range(self.shape[1]) if self.grid[r][c] == 0]

    def cell_to_xy(self, cell: Cell) -> np.ndarray:
        rows, cols = self.shape
        return np.array([(cell[1] + 0.5) - cols / 2, rows / 2 - (cell[0] + 0.5)], dtype=np.float64)

    def xy_to_cell(self, xy) -> Cell:
        rows, cols = self.shape
        return int(np.floor(rows / 2 - xy[1])), int(np.floor(xy[0] + cols / 2))

    @property
    def goal_xy(self) -> np.ndarray:
        return self.cell_to_xy(self.goal_cell)

    def distances(self, source: Cell) -> dict[Cell, int]:
        """Cell moves from ``source`` to every free cell reachable from it (breadth-first search)."""
        if not self.is_free(source):
            raise ValueError(f"{self.name} maze: cell {source} is a wall or outside the maze")
        dist = {source: 0}
        queue = deque([source])
        while queue:
            r, c = queue.popleft()
            for nxt in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if nxt not in dist and self.is_free(nxt):
                    dist[nxt] = dist[(r, c)] + 1
                    queue.append(nxt)
        return dist

    def path(self, start: Cell, goal: Cell) -> list[Cell]:
        """A shortest path of cells from ``start`` to ``goal``, both included (ties: the first neighbour in
        up, down, left, right order, so the path is a fixed function of the two cells)."""
        to_goal = self.distances(goal)
        if start not in to_goal:
            raise ValueError(f"{self.name} maze: no path from {start} to {goal}")
        path = [start]
        while path[-1] != goal:
            r, c = path[-1]
            path.append(min(((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)),
                            key=lambda n: to_goal.get(n, len(to_goal) + 1)))
        return path


MAZES: dict[str, Maze] = {
    "umaze": Maze("umaze", _U_MAZE, "PointMaze_UMaze-v3", goal_cell=(1, 1), episode_length=300, max_segment=2),
    "medium": Maze("medium", _MEDIUM_MAZE, "PointMaze_Medium-v3", goal_cell=(6, 6), episode_length=600,
                   max_segment=4),
    "large": Maze("large", _LARGE_MAZE, "PointMaze_Large-v3", goal_cell=(7, 9), episode_length=800, max_segment=6),
}


def get_maze(name: str) -> Maze:
    if name not in MAZES:
        raise ValueError(f"unknown maze '{name}'; supported: {', '.join(MAZES)}")
    return MAZES[name]


def task_text(maze: str) -> str:
    """The task string of PointMaze datasets and envs."""
    return f"reach the goal of the {maze} maze"


def evaluation_starts(maze: Maze, longest_segment: int | None = None) -> list[Cell]:
    """The evaluation start cells: every free cell whose shortest path to the goal is longer than
    ``longest_segment`` cell moves (default: the collector's ``maze.max_segment``), so that no single
    goal-to-goal segment of the data joins a start to the goal. Sorted by (row, col)."""
    limit = maze.max_segment if longest_segment is None else longest_segment
    to_goal = maze.distances(maze.goal_cell)
    return sorted(cell for cell, d in to_goal.items() if d > limit)


@dataclass
class WaypointController:
    """D4RL maze2d's waypoint controller: steer to the centre of the next cell on a shortest path to the
    goal cell, then to the goal point itself, with a PD law on the point's position.

    ``action = clip(kp * (waypoint - position) - kd * velocity, -1, 1)`` (D4RL's ``p_gain = 10``,
    ``d_gain = -1``). The waypoint is the second cell of the shortest path from the point's current cell, so
    the controller replans every step.
    """

    maze: Maze
    kp: float = 10.0
    kd: float = 1.0

    def waypoint(self, position: np.ndarray, goal_cell: Cell, goal_xy: np.ndarray) -> np.ndarray:
        cell = self.maze.xy_to_cell(position)
        if not self.maze.is_free(cell) or cell == goal_cell:
            return goal_xy  # at the goal cell (or grazing a wall's edge): head for the point itself
        path = self.maze.path(cell, goal_cell)
        return goal_xy if len(path) == 2 else self.maze.cell_to_xy(path[1])

    def __call__(self, position: np.ndarray, velocity: np.ndarray, goal_cell: Cell, goal_xy: np.ndarray) -> np.ndarray:
        target = self.waypoint(position, goal_cell, goal_xy)
        return np.clip(self.kp * (target - position) - self.kd * velocity, -1.0, 1.0)
