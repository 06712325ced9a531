"""What clients and the server share, beside the generated messages of :mod:`recede.v1`.

``state`` is the State record, ``messages`` the conversions between arrays and messages,
``streams`` the Zenoh key scheme and each stream's message type and encoding, ``zenoh_config``
safe Zenoh sessions, ``policy`` the evaluation of a published plan, ``quat`` vectorised
quaternions, ``home`` the ``home`` keyframe, ``version`` recede's version. Nothing here imports
the planning engine, and MuJoCo only inside ``home``'s functions; ``state``, ``policy``,
``quat`` and ``home`` import numpy at most, so the engine uses them without loading protobuf.
"""
