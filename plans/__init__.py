"""DoE test plans: factors, constraints, operating points, designs, augmentation, ordering."""
