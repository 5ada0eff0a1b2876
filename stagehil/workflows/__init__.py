"""The user's verbs that run to an end: ``identify``, ``tune``, ``simulate``, ``reproduce``,
``benchloop`` (``stagehil bench loop``), ``record`` and ``report``, with ``progress`` for the
long ones. Each builds what it runs with ``runtime.rig``.
"""
