# The ideal world: every effect at its neutral value, the renderer as before issue 13 (bit for
# bit): two perfect coaxial Lambertian cylinders, pinhole camera sampled at pixel centres, no
# inverse-square fall-off, steady ambient, linear projector, a robot that reaches exactly
# what it is told. Keys and units: slvs_sim/slvs_sim/world.py and the package README.
name: ideal
scene: {}
radiometry: {}
noise: {}
optics: {}
robot: {}
