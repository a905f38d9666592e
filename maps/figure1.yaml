# chronofleet native map, graph form; see docs/formats.md.
#
# The warehouse floor plan of the paper's Figure 1 (nodes A-R), redrawn for chronofleet: the
# figure itself is not reproduced in the text we have, so the layout below is ours.  It is built
# so that the four routes of the paper's results listing are routes in it:
#   Robot 1  B -> A -> C -> D -> H -> I -> N
#   Robot 2  L -> K -> I -> H -> D -> C -> Q
#   Robot 3  E -> D -> H -> I -> N -> O -> P
#   Robot 4  M -> K -> I -> N -> O -> Q -> R
#
#   y=0   B---A   E   F   G   M          stations along the north wall
#             |   |   |   |   |
#   y=1       C---D---H---I---K---L      main aisle, west to east
#             |           |   |
#   y=2   R---Q-----O-----N   J          south loop
#                   |
#   y=3             P                    pick station
#
# Every lane is two-way with weight 1, so each move takes one time step as in the listing
# (the Q-O and O-N lanes are 1.5 long on the plane but also weighted 1).
name: figure1
description: >-
  Warehouse floor plan of the paper's Figure 1: 18 waypoints A-R, a west-east main aisle
  C-D-H-I-K-L, stations on the north wall, and a south loop Q-O-N; all lanes two-way, weight 1.
nodes:
  - {id: A, x: 1, y: 0}
  - {id: B, x: 0, y: 0}
  - {id: C, x: 1, y: 1}
  - {id: D, x: 2, y: 1}
  - {id: E, x: 2, y: 0}
  - {id: F, x: 3, y: 0}
  - {id: G, x: 4, y: 0}
  - {id: H, x: 3, y: 1}
  - {id: I, x: 4, y: 1}
  - {id: J, x: 5, y: 2}
  - {id: K, x: 5, y: 1}
  - {id: L, x: 6, y: 1}
  - {id: M, x: 5, y: 0}
  - {id: N, x: 4, y: 2}
  - {id: O, x: 2.5, y: 2}
  - {id: P, x: 2.5, y: 3}
  - {id: Q, x: 1, y: 2}
  - {id: R, x: 0, y: 2}
edges:
  # north wall and main aisle
  - {from: B, to: A, weight: 1}
  - {from: A, to: C, weight: 1}
  - {from: E, to: D, weight: 1}
  - {from: F, to: H, weight: 1}
  - {from: G, to: I, weight: 1}
  - {from: M, to: K, weight: 1}
  - {from: C, to: D, weight: 1}
  - {from: D, to: H, weight: 1}
  - {from: H, to: I, weight: 1}
  - {from: I, to: K, weight: 1}
  - {from: K, to: L, weight: 1}
  - {from: K, to: J, weight: 1}
  # south loop
  - {from: C, to: Q, weight: 1}
  - {from: Q, to: R, weight: 1}
  - {from: Q, to: O, weight: 1}
  - {from: O, to: P, weight: 1}
  - {from: O, to: N, weight: 1}
  - {from: N, to: I, weight: 1}
