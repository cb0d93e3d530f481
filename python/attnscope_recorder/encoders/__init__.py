"""Encoders a policy needs beside itself: `minilm`, the all-MiniLM-L6-v2 sentence embedding."""
