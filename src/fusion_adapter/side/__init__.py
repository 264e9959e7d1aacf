"""Side branches: networks that see what the tracker cannot (transparency, depth, thermal, ...).

Built-ins register themselves here; ``fa.side_branches.list() / create(name, **kwargs)`` use them.
"""
