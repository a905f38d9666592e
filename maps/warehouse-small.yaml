# chronofleet native map, grid form ('.' free, '@' blocked); see docs/formats.md.
# Designed for chronofleet after Table 2 of the paper; see maps/README.md.
name: warehouse-small
description: >-
  Small warehouse, 20x20: three columns of 2x4 shelf blocks in six rows, one-cell aisles between
  them, open staging areas on the left and right and a wide aisle along the bottom.
connectivity: 4
grid:
  - "...................."
  - "...@@@@.@@@@.@@@@..."
  - "...@@@@.@@@@.@@@@..."
  - "...................."
  - "...@@@@.@@@@.@@@@..."
  - "...@@@@.@@@@.@@@@..."
  - "...................."
  - "...@@@@.@@@@.@@@@..."
  - "...@@@@.@@@@.@@@@..."
  - "...................."
  - "...@@@@.@@@@.@@@@..."
  - "...@@@@.@@@@.@@@@..."
  - "...................."
  - "...@@@@.@@@@.@@@@..."
  - "...@@@@.@@@@.@@@@..."
  - "...................."
  - "...@@@@.@@@@.@@@@..."
  - "...@@@@.@@@@.@@@@..."
  - "...................."
  - "...................."
