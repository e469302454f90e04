# Integration settings (notes §7): fixed-step RK4 at h = 1 ms, the law evaluated at every stage.
defaults:
  - sim_schema
  - _self_
horizon: 10.0            # simulated time (s), a whole multiple of dt
dt: 0.001                # integrator step (s)
method: rk4              # rk4 | heun | euler (compiled) | rk45 | rk23 | dop853 | radau | bdf | lsoda
control: continuous      # continuous | sampled (zero-order hold over sample_period)
sample_period: null      # s, a multiple of dt; needed when control = sampled
output_dt: 0.01          # spacing of stored trajectory rows (decimation; metrics use every step)
divergence_bound: 1.0e6  # |state| above this stops the run with status diverged
store_trajectory: true   # false: metrics only (identical numbers, no rows)
trajectory_dtype: float64  # float32: the stored channels rounded to float32 (another run id)
v_limit: null            # saturation of (v1, v2, w): null, one number, or [v1, v2, w]
force_limit: null        # saturation of the physical forces: null, one number, or [f_x, f_y]
noise_std: 0.0           # measurement noise std on x1..x6: one number or six
noise_seed: 0            # seed of the measurement noise
input_gain: null         # input-channel gain: null (1), one number, or one per channel:
                         # [v1, v2, w] at thesis, [v1, v2] at chained, [f_x, f_y] at physical
input_bias: null         # input-channel bias: null (0), one number, or one per channel
input_delay: 0           # actuator delay in whole control periods (needs control = sampled)
rtol: 1.0e-9             # adaptive methods only
atol: 1.0e-11
