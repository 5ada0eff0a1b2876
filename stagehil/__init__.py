"""stagehil: hardware-in-the-loop control of piezoelectric nano-positioning stages.

The subpackages are layers, each one kind of thing, and a layer imports only those below it
(the whitelists are data in ``tests/test_layers.py``; docs/architecture.md maps every module):

- ``numerics``: the numeric core, plain functions and small classes over numpy, no I/O
  (hysteresis, plant, dynamics, margins, excitation, reference, metrics, the stage model);
- ``control``: the controllers, one module each, behind one interface;
- ``runtime``: what runs a loop (the engine and its ring, the cycle, safety, the driver and
  amplifier protocols, the rig builder);
- ``wire``: the ZeroMQ protocol (error codes, commands, typed replies, states, telemetry
  framing), the client and CURVE authentication;
- ``workflows``: identify, tune, simulate, reproduce, bench loop, record, report;
- ``daemon``: ``stagehil run``, the service and loop processes;
- ``facility``: clients of the wire for a facility (the EPICS IOC, the Bluesky device, their
  moves, the scope);
- ``cli``: the command line.

Beside them, what every layer may use: ``errors``, ``config``, ``log``, ``systemd`` and ``jit``
(the compiled kernels' decorator and cache). ``hysteresis``, ``daq``, ``client`` and ``bluesky``
are the public import paths of outside code (scripts, third-party drivers, notebooks), kept
as they were; they only re-export. Importing stagehil has no side effect on the process.
"""

__version__ = "0.1.0"
