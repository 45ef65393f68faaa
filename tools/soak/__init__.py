"""Soak and fault runs of recording, rollout and serving on the simulated arm (``examples/soak_*.py``).

- ``faults``: a seeded fault plan and the injector that kills / restarts and pauses / resumes the sim bridge;
- ``probe``: runs a LeRobot CLI (``lerobot-record``, ``lerobot-rollout``) in a child process and logs, as
  JSON lines, every observation, command, recorded frame, saved episode and policy reset it sees;
- ``checks``: what the runs assert: the dataset read back with ``LeRobotDataset`` against the probe's log
  (lost, corrupted, half-written episodes, frame counts, timestamps), frames recorded while the bridge was
  not answering, the age of every command the arm executed (the bridge's ``--event-log``), observer resets.

Nothing here is imported by the plugin itself, and it is not installed with it: it runs from a checkout
(the repository root on ``sys.path``: ``python -m pytest`` and ``examples/soak_*.py`` put it there).
"""
