"""Dataset sources: each turns a dataset (or the synthetic world) into FramePairs."""
