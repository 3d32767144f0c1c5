"""Motion import and export: drive an avatar with captured motion (docs/motion.md).

* :mod:`~xavatar.motion.bvh` — BVH reader (any channel order) and writer.
* :mod:`~xavatar.motion.skeletons` — skeleton families (CMU, Mixamo/MotionBuilder, SMPL-X names,
  our Anny export) and their joint-name maps.
* :mod:`~xavatar.motion.retarget` — rotation transfer through the kinematic tree.
* :mod:`~xavatar.motion.npz` — AMASS / GRAB npz, our Anny npz, joint positions.
* :mod:`~xavatar.motion.fit` — inverse kinematics on joint positions.
* :mod:`~xavatar.motion.arkit` — Live Link Face CSV → Anny's 52 ARKit facial actions.
* :mod:`~xavatar.motion.importer` / :mod:`~xavatar.motion.export` — take folders in and out.
"""

#: Motion files ``xavatar animate --motion`` imports on the fly.
MOTION_SUFFIXES = (".bvh", ".npz", ".csv")
