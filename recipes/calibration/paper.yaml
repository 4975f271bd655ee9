# The calibration of the paper's rig (Li et al., Int. J. Precis. Eng. Manuf. 2014, Section 4),
# in the microalign.calibration/1 format (see microalign.plugins.calibration).
#
# The matrices are ^M R_c written as rows; their columns are n (image u), o (image v) and
# a (optical axis), unit vectors in the manipulator frame M. They are the paper's, with one
# correction: R_R's printed entry 0.0482 (first row, second column) is a typo for 0.482. As
# printed, R_R's column o has norm 0.877 and det R_R = 0.79; corrected, its column norms are
# 0.9996, 0.9999, 1.0004 and det 0.9997.
#
# Even corrected, the printed matrices (three digits) are not exactly orthonormal: R_R's columns
# n and o are 0.89 deg from perpendicular. The loader accepts them (within 0.02) with a warning
# and replaces each by its nearest proper rotation (SVD polar factor). The simulated bench's
# default true calibration is that same nearest rotation with these scales, so on the default
# bench this file is exact.
format: microalign.calibration/1
made:
  when: "2014-01-01"
  how: "the paper's Section 4 matrices and scales, R_R's 0.0482 corrected to 0.482"
  residuals_px: null
cameras:
  L:
    rotation:
      - [-0.999, 0.012, -0.054]
      - [-0.051, -0.514, 0.856]
      - [-0.019, 0.858, 0.514]
    scale_um_per_px: [0.310, 0.313]
    principal_point_px: null
  R:
    rotation:
      - [0.031, 0.482, -0.876]
      - [-0.999, 0.010, -0.033]
      - [0.012, 0.876, 0.482]
    scale_um_per_px: [0.310, 0.311]
    principal_point_px: null
