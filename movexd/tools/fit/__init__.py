"""movex-fit: fit, cross-validate, evaluate and plot energy-shaping hip controllers."""
