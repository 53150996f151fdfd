"""2D markers: label and detection types, the simulated detector and labeller, session IO.

The heatmap network (torch), ONNX export and ONNX Runtime inference join later.
"""
