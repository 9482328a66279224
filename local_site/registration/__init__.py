"""Online camera-to-robot registration (paper §3.1): the arm carries its blue marker
through the corners of squares, each stop is seen by the camera, and a least-squares
rigid transform maps camera-frame marker centres onto base-frame ones.

marker.py finds the marker in an RGB-D frame, solve.py fits the transform, stops.py
plans the arm's stops, service.py runs it all on Zenoh.
"""
