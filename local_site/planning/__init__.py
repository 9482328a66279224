"""Planning maths for mobile manipulation on the local site, free of Zenoh and services:
floor occupancy grids (boxes, depth points, an overhead camera through a homography),
grid routes (A* / Dijkstra with a clearance cost, operator via points), the base stand
point for a set of selected objects (seed 003 eqs. 19-21) and the pick-and-place FSM
(seed 004 III-D). World-frame floor coordinates are (x, y) metres; grids index (row, col)
with rows along +y and columns along +x."""
