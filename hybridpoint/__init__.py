"""hybridpoint: interest points that match across fisheye and perspective cameras."""

__version__ = "0.1.0"
