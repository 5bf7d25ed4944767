# e2h_torch default configuration (mirrors e2h_torch.config.DEFAULTS; a test keeps them equal).
# Copy this file, change what you need, and pass it with --config.

filter:
  kernel_size: 5          # hybrid median window, odd >= 3

edges:
  # Gradient-magnitude thresholds: intensity of the [0, 1] image per pixel
  # (normalised Sobel), or fractions of each image's maximum when relative: true.
  # From cv2.Canny's thresholds on uint8: t = t_cv / (8 * 255).
  low_threshold: 0.04
  high_threshold: 0.1
  sigma: 1.0              # Gaussian smoothing in pixels before the gradients
  relative: false
