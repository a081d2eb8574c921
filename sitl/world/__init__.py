"""The simulated world: obstacles of the paper's farmland (§2.6) and the sensors that see them.

* :mod:`sitl.world.scene`: the obstacles (wire poles, trees) and the scene files.
* :mod:`sitl.world.pose`: the vehicle's true pose every sensor is stepped with.
* :mod:`sitl.world.radar`: the radar emulator (pure), :mod:`sitl.world.radar_port`: its pty.
* :mod:`sitl.world.camera`: the camera emulator (pure), :mod:`sitl.world.camera_server`: its
  MJPEG stream.
* :mod:`sitl.world.truth`: closest approach to each obstacle, the flown track.
* :mod:`sitl.world.options`: the sensor options both world modes share.
* ``python -m sitl.world``: the sensors for an external vehicle read over MAVLink
  (:mod:`sitl.world.runner`); ``python -m sitl.vehicle --scene``: the same sensors inside the
  simulator, from its true pose at every physics step (:mod:`sitl.world.sim_world`).
"""
