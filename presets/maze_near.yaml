# Overlay: a Maze goal 12 cells from the start centre (shortest 4-connected path), for learning
# studies that must finish on a CPU. The same pre-training serves every Maze goal.
#   skimo train --preset maze --preset maze_near
overlay: true
applies_to: [maze]
description: "Maze with the goal at (16, 24): 12 cells from the start by the shortest path (the paper's (18, 8) is 34)."
env:
  goal: [16.0, 24.0]
  tasks: ["reach goal (16, 24) within radius 2.0, starting from (10, 24) + U(-2, 2)^2"]
