"""The digital twin of the rig (ARCHITECTURE §7): tank, particle physics under the applied
acoustic field, both cameras' images, and the hydrophone stage.

Modules:

- :mod:`.dynamics`: the particle's equation of motion (gravity, buoyancy, Schiller-Naumann
  drag, added mass, walls) and its fixed-step semi-implicit integrator.
- :mod:`.scenario`: the validated scenario file (particle, release, flow, imaging, seed).
- :mod:`.field`: the acoustic radiation force at the particle from the applied hologram
  through the shared propagator (``common.acoustics``), cached per hologram.
- :mod:`.streaming`: the optional Eckart acoustic-streaming model along the beam.
- :mod:`.hydrophone`: the needle hydrophone on its slightly misaligned stage.
- :mod:`.twin`: one episode of the world (particle + field + hydrophone), deterministic for
  a seed.
- :mod:`.service`: the Zenoh process (``python -m services.simulator``).

``optics`` and ``render`` (the camera models) are written separately and called from here.
"""
