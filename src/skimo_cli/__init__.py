"""skimo: SkiMo (Skill-based Model-based RL) as an installable command-line tool."""

__version__ = "0.1.0.dev0"
