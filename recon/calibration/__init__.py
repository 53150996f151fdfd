"""ChArUco camera calibration: board geometry and rendering, synthetic views, corner detection."""
