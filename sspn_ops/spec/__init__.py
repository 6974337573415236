"""What the ops compute and accept: the argument contract (contract.py) and the pure-PyTorch
reference (reference.py) every backend is tested against. The bottom layer: imports nothing of the
package, and everything above may import it (docs/design.md, "Layers")."""
