"""TSFormer and its ablation variants (pure PyTorch)."""
