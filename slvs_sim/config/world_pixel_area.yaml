# The ideal world seen by a camera that integrates each pixel's area: perfect coaxial
# Lambertian pipes, steady light, exact robot (as `ideal`), but the pixels at the groove's
# edges integrate 4 x 4 sub-pixel rays in n-rooks positions (16 coverage levels per edge).
# Why it exists: `ideal` samples pixel centres, so the gap's edges, and with them the
# sub-pixel seam y_s, move in whole pixels (0.57 mm at 640 x 512 and 0.45 m): a staircase
# with a dead zone of ~0.25 mm and jumps of ~0.2 mm, which a servo with a 0.02 mm tolerance
# hunts across (measured: slvs_sim/README.md, "Which world"). A real sensor integrates
# its pixel area; this world is the cheapest one in which the seam is continuous.
# Keys and units: slvs_sim/slvs_sim/world.py and the package README.
name: pixel_area
scene: {}
radiometry: {}
noise: {}
optics:
  # pixel-area integration at edges: 4 x 4 sub-pixel rays, n-rooks [1: pixel centres]
  supersampling: 4
  subsample_rooks: true
robot: {}
