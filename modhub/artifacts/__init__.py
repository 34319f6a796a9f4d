"""What an artifact is on disk: safetensors files with content-intrinsic modhub.* header keys, and their manifests."""
