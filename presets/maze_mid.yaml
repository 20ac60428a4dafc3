# Overlay: a Maze goal 20 cells from the start centre (shortest 4-connected path), between
# `maze_near` (12) and the paper's goal (34). The same pre-training serves every Maze goal.
#   skimo train --preset maze --preset maze_mid
overlay: true
applies_to: [maze]
description: "Maze with the goal at (18, 18): 20 cells from the start by the shortest path (the paper's (18, 8) is 34)."
env:
  goal: [18.0, 18.0]
  tasks: ["reach goal (18, 18) within radius 2.0, starting from (10, 24) + U(-2, 2)^2"]
