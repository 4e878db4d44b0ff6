"""dbb_gym: multirobot transport of deformable sheets as benchmark environments.

Reference implementation of "Multirobot transport of deformable objects with collision
avoidance" (deformable bounding box model, identification, nominal controllers and
CBF-QP safety filter) on a simulated mass-spring-damper sheet.
"""

__version__ = "0.1.0"
