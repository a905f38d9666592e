"""Robot client: the embeddable side a robot runs to receive its timed path and report progress.

It is built on the protocol shared with the coordinator; see docs/architecture.md for where it
fits.  The planning core it relies on lives in ``shared``.
"""
