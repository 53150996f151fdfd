"""3D reconstruction: skeleton definitions, forward kinematics, the latent pose space, the camera
model, triangulation and the ground-truth motion generator of the simulated rig."""
