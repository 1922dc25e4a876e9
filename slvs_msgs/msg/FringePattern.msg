# One projected sinusoidal fringe pattern of a phase-shifting set.
# Intensity at projector column x (pixels, pixel centres at integers):
#   I(x) = A + B cos(2 pi x / period_px - phase_shift)
# with phase_shift = 2 pi step / steps.

uint16 group            # frequency group index within the set (0 = unit period, coarsest)
float64 period_px       # fringe period T along projector columns, projector pixels
uint16 steps            # phase steps N in this group (>= 3)
uint16 step             # index n of this pattern in its group, 0 .. steps-1
float64 phase_shift     # 2 pi n / N, rad
uint32 width_px         # projector image width, pixels (columns)
uint32 height_px        # projector image height, pixels (rows)
