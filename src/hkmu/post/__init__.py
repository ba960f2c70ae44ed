"""Post-processing: CAM cutter-location programs to corrected, path-controlled machine programs."""
