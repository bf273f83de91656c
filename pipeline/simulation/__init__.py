"""The simulator: radar networks with known biases, written as a user would receive them."""
