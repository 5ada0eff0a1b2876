"""A facility's clients of the daemon, over the wire only: the EPICS IOC (``ioc``,
``_ioc_server``), the ophyd-async device for Bluesky (``bluesky``), the moves they share
(``moves``) and the live scope (``scope``). Each has its optional extra (``epics``,
``bluesky``, ``scope``); nothing here touches the loop.
"""
