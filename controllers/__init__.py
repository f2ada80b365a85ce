"""The paper's estimation and control stack (guidance, ESOs, obstacle tracking, NMPC, allocation).

It imports neither mujoco, twin nor sensors: it must run unchanged on the real vehicle.
"""
