"""Planning: cylinder collision model, lift-over path, B-spline and Ruckig timing, validation. Units mm, degrees, seconds."""
