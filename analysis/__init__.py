"""Analysis of reconstructed kinematics (joint angles, gait, verification against IMUs and paw
contacts). Nothing here yet: it builds on reconstruction."""
