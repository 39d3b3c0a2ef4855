"""Models of t2s (nn.Modules only; training loops live in t2s_train.recipes)."""
