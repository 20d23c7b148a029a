"""What users look at: colour-transfer PLYs and PNGs, the HTML viewer."""
