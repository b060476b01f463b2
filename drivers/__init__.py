"""Hardware drivers behind small Protocols (see ``drivers.protocols``). Units are converted here."""

import logging as _logging

# A library logs; the application decides where it goes (the station's log file). Without this,
# Python would print warnings of drivers/ on stderr when no handler is configured.
_logging.getLogger("drivers").addHandler(_logging.NullHandler())
