"""Datasets: the synthetic NOCS-format generator, converters of the official layouts,
the annotation index, and the PyTorch dataset with exact 9D augmentation."""
