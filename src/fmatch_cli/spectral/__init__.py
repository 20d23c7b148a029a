"""The spectral stage: Laplacian, mass, eigenbasis, gradients, WKS, and its cache."""
