"""chronofleet's planning core: graph, maps, costs, reservations, planners and audit.

Everything in this package is pure Python and NumPy/SciPy: no files, no sockets, no Zenoh.  The
coordinator daemon, robot clients and command line are thin shells around it.
"""
