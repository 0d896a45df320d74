"""Vehicle motion: calibrated kinematic bicycle model and the motion-primitive library.

* :mod:`emts.motion.bicycle`: ``BicycleParams``, ``rollout_np``, ``rollout_torch``
  (``[throttle, steer]`` sequences -> ``[x, y, theta, v]`` states), calibrated to MetaDrive.
* :mod:`emts.motion.library`: ``build_library`` / ``save_library`` / ``load_library``.
* :mod:`emts.motion.calibrate`, :mod:`emts.motion.metadrive_rollout`: fitting the model to
  MetaDrive and open-loop execution there.
"""
