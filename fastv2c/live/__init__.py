"""Live depth cameras: frame sources, hand tracking across frames, temporal smoothing, the live loop.

The pipeline takes the camera from each frame (intrinsics, depth unit), so any sensor and
resolution works; see :mod:`fastv2c.live.sources`, :mod:`fastv2c.live.tracking` and
:mod:`fastv2c.live.loop`.
"""
