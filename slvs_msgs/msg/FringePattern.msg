# One projected sinusoidal fringe pattern of a phase-shifting set.
# Intensity at projector column x (pixels, pixel centres at integers):
#   I(x) = A + B cos(2 pi x / period_px - phase_shift)
# with phase_shift = 2 pi step / steps.
# `direction` says which projector coordinate x is: columns (U_p, vertical fringes, the
# default and the only one the phase_decoder decodes), rows (V_p, horizontal fringes,
# period_px in projector rows), or a flat (uniform) frame of `level` (the white and black
# frames of a calibration capture; group, period_px, steps, step, phase_shift are 0).

uint8 DIRECTION_COLUMNS=0
uint8 DIRECTION_ROWS=1
uint8 DIRECTION_FLAT=2

uint16 group            # frequency group index within the set (0 = unit period, coarsest)
float64 period_px       # fringe period T along projector columns, projector pixels
uint16 steps            # phase steps N in this group (>= 3)
uint16 step             # index n of this pattern in its group, 0 .. steps-1
float64 phase_shift     # 2 pi n / N, rad
uint32 width_px         # projector image width, pixels (columns)
uint32 height_px        # projector image height, pixels (rows)
uint8 direction          # DIRECTION_COLUMNS (0), DIRECTION_ROWS (1) or DIRECTION_FLAT (2)
float64 level           # DIRECTION_FLAT only: projected value, fraction of full scale 0 .. 1
