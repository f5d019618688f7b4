"""The procedural synthetic world, written as a genuine nuScenes v1.0 dataroot (``beverse generate``).

Modules, by concern: :mod:`~beverse.synth.geometry` (2D helpers, box corners, polylines), :mod:`~beverse.synth.world`
(static world: roads, lanes, crossings, buildings, pedestrian graph), :mod:`~beverse.synth.agents` (ego and agent
simulation over a scene), :mod:`~beverse.synth.render` (cameras, ground texture, box rendering, LiDAR),
:mod:`~beverse.synth.schema` (nuScenes names, tokens), :mod:`~beverse.synth.maps` (map expansion JSON, semantic
prior mask), :mod:`~beverse.synth.writer` (the tables and files of a dataroot), :mod:`~beverse.synth.replicate`
(a large table set replicated from a small dataroot) and :mod:`~beverse.synth.cli` (the ``generate`` command).
"""
