"""Rotation utilities (public namespace ``jaxmpc.rotations``): SO(3), Euler Z-Y-X, quaternions."""

from jaxmpc._rotations import euler_rates as euler_rates
from jaxmpc._rotations import euler_to_quat as euler_to_quat
from jaxmpc._rotations import euler_to_rot as euler_to_rot
from jaxmpc._rotations import quat_mul as quat_mul
from jaxmpc._rotations import quat_normalize as quat_normalize
from jaxmpc._rotations import quat_to_rot as quat_to_rot
from jaxmpc._rotations import rot_to_euler as rot_to_euler
from jaxmpc._rotations import rot_to_quat as rot_to_quat
from jaxmpc._rotations import rot_x as rot_x
from jaxmpc._rotations import rot_y as rot_y
from jaxmpc._rotations import rot_z as rot_z
from jaxmpc._rotations import skew as skew
from jaxmpc._rotations import so3_exp as so3_exp
from jaxmpc._rotations import so3_log as so3_log
from jaxmpc._rotations import unwrap_angle as unwrap_angle
