"""CAD meshes, CPU/GPU rendering (RGB, depth, CAD-frame point maps, instance ids), the six views."""
