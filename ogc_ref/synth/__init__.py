"""Renderers of real meshes into the official layouts (URDF / SDF models through pybullet).

`bullet` opens a model in its own pybullet physics server (CPU, `p.DIRECT`), sets joint states,
reads link poses and renders depth with a per-link label, back-projected into a camera frame;
`render_sapien` writes articulated objects in the official SAPIEN (MultiBodySync) layout,
`render_rooms` rooms of moving objects in the official OGC-DR layout. pybullet is an optional
dependency (`pip install -e ".[render]"`); `bullet.require()` names it when it is missing.
"""
