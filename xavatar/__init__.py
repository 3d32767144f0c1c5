"""xavatar: animatable, textured, expressive human avatars from scans or RGB-D video.

Layers (imports only point down): ``body`` → ``data`` / ``render`` / ``model`` →
``train`` / ``animate`` / ``eval`` / ``register`` → ``cli``.  See ``docs/design.md``.
"""

__version__ = "0.1.0"
