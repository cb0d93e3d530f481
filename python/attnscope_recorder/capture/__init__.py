"""Capture: which modules hold the attention (`select`), the hooks that keep each layer's
post-softmax probabilities for the step (`hooks`), and the `nn.MultiheadAttention` forward that
exposes them (`mha`)."""
