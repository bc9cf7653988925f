"""PANGU-compatible server: existing PANGU clients drive lunarsim scenes.

``codec``        the PANGU network protocol as bytes <-> messages (pure, fuzzable)
``conventions``  PANGU frames and angles against lunarsim's (the one conversion table)
``service``      terrain, renderer, sensor and ray casts answering the requests
``server``       the TCP server (``lunarsim serve``)
``client``       a Python client of the same protocol (used by the tests)
"""
