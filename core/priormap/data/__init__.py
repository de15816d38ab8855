"""Data layer: AV2-layout drives (real AV2 and the synthetic world) read into typed samples and tensors."""
