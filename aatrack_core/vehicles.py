"""Typical sizes of AU-AIR's classes (class id = position in AU-AIR's categories list)."""

CATEGORIES = ["Human", "Car", "Truck", "Van", "Motorbike", "Bicycle", "Bus", "Trailer"]

# class id -> (length, width, height) in metres
CLASS_DIMS = {0: (0.5, 0.5, 1.7), 1: (4.4, 1.8, 1.45), 2: (7.5, 2.4, 3.0), 3: (5.2, 2.0, 2.1),
              4: (2.0, 0.8, 1.4), 5: (1.8, 0.6, 1.5), 6: (11.0, 2.5, 3.1), 7: (8.0, 2.5, 3.0)}
