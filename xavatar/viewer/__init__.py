"""The browser viewer (``xavatar view``), an optional extra: ``pip install xavatar[viewer]``.

Importing this package does not import viser; :class:`Viewer` does (and says how to install it
when it is missing)."""


def __getattr__(name: str):
    if name in ("Viewer", "view", "require_viser"):
        from xavatar.viewer import app

        return getattr(app, name)
    raise AttributeError(name)


__all__ = ["Viewer", "view", "require_viser"]
