"""Crazyflie 2.x (cf2x) rigid-body model for PyBullet.

- ``params``: the published airframe figures, rotor/drag coefficients and DSL PID gains;
- ``cf2x.urdf``: our URDF written from those figures;
- ``control``: the DSL cascaded PID, vectorised over drones (plus a per-drone reference);
- ``world``: a PyBullet client with N drones, rotor forces, drag and batched state reads.

The bus-free swarm engine built on them is ``physics_server.server``; docs/physics.md describes
the model.
"""
