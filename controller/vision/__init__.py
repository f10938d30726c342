"""Vision: preprocess -> segment -> recognise (fd | svm | fused) -> pose (msm | fft). Pure functions over numpy arrays; units px and degrees."""
