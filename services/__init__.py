"""hyloc services: each a pure core (core.py), a bus adapter (node.py) and a main (__main__.py)."""
