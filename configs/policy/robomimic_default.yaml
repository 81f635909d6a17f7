# robomimic's BC-Transformer-GMM defaults (embed 512, 6 layers, 8 heads, dropout 0.1, context 10, 5 modes).
base: robomimic_default
