"""Pipeline 3: stockpile and object volumes from depth-camera frames or point clouds.

Stages: :mod:`.scan` (read/validate) → :mod:`.fusion` (place frames by pose, ICP, fuse on a
height grid) → :mod:`.ground` (MLESAC/RANSAC plane) → :mod:`.segment` (objects above the
ground) → :mod:`.measure` (2.5D and hull volumes) ; :mod:`.pipeline` chains them, :mod:`.report`
writes the pictures. Pose fusion: :mod:`.ekf`, :mod:`.calibrate`.
"""
