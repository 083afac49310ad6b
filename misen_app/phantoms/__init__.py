"""Digital phantoms with ground truth: the head CT phantom (demo case) and the anthropomorphic skull."""
