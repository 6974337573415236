"""Training-free depth completion and what it needs: sparse sampling, depth and RGB files,
the synthetic demo scene, figures and the receptive-field study. Built on the ops only."""
