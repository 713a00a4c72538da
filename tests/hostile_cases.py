"""The hostile pass, as data: what a careless or hostile user gives each public function, each
container and each command, and what must come back. ``tests/test_rules.py`` runs every case.

A case of the Python API is an expression, evaluated in a namespace that holds every public
name of ``cfc_jax`` and ``np``, ``jnp``, ``jax``; ``P`` (``paper_params()``), ``Q``
(``case_study_params()``), ``C`` (``tracking_cost()``), ``B`` (a 1 kHz board with 10 kHz
sensors), ``R`` (a short reduced run), ``PB`` (``P`` with ``k_k`` batched) and ``T`` (the suite's
temporary folder). A case of the command line is its arguments; ``{out}`` stands for an output
folder that must not exist afterwards.
"""

# ------------------------------------------------------------------ rule 1: choices
# (function call with ``{v}`` where the choice goes, the choice's name in the message, the
# valid values that must be listed). Every public function or method that takes one of
# CHOICE_ARGUMENTS is here, for each such argument (tests/test_rules.py checks the coverage).
CHOICE_ARGUMENTS = ("model", "integrator", "checkpoint", "aggregate", "mode", "profile", "platform", "dtype")

CHOICES = [
    ("simulate(P, model={v}, t_final=0.05)", "model", "'reduced'"),
    ("simulate(P, integrator={v}, t_final=0.05)", "integrator", "'rk4'"),
    ("simulate(P, checkpoint={v}, t_final=0.05)", "checkpoint", "'segments'"),
    ("sweep(P, {{'k_k': [1.0]}}, model={v}, t_final=0.05)", "model", "'full'"),
    ("sweep(P, {{'k_k': [1.0]}}, integrator={v}, t_final=0.05)", "integrator", "'euler'"),
    ("plan_sweep(P, {{'k_k': [1.0]}}, model={v}, t_final=0.05)", "model", "'full'"),
    ("plan_sweep(P, {{'k_k': [1.0]}}, integrator={v}, t_final=0.05)", "integrator", "'euler'"),
    ("optimize_gains(P, C, model={v}, steps=1, t_final=0.05)", "model", "'reduced'"),
    ("optimize_gains(P, C, aggregate={v}, steps=1, t_final=0.05)", "aggregate", "'cvar'"),
    ("optimize_gains(P, C, mode={v}, steps=1, t_final=0.05)", "mode", "'auto'"),
    ("plan_optimize(P, C, model={v}, t_final=0.05)", "model", "'full'"),
    ("plan_optimize(P, C, aggregate={v}, t_final=0.05)", "aggregate", "'worst'"),
    ("plan_optimize(P, C, mode={v}, t_final=0.05)", "mode", "'auto'"),
    ("pareto_front(P, [1.0], model={v}, steps=1, t_final=0.05)", "model", "'reduced'"),
    ("modes(P, {v})", "model", "'full'"),
    ("max_stable_dt(P, {v})", "model", "'full'"),
    ("max_stable_dt(P, 'reduced', {v})", "integrator", "'rk4'"),
    ("max_stable_dts([P], {v})", "model", "'full'"),
    ("max_stable_dts([P], 'reduced', {v})", "integrator", "'rk4'"),
    ("initial_state(P, {v})", "model", "'reduced'"),
    ("twin(P, {v})", "model", "'full'"),
    ("rollout_metrics(P, model={v}, integrator='rk4', dt=1e-3, n_seg=5, save_every=10)", "model", "'reduced'"),
    ("rollout_metrics(P, model='reduced', integrator={v}, dt=1e-3, n_seg=5, save_every=10)", "integrator", "'rk4'"),
    ("reverse_checkpoint({v}, 16, 1000)", "model", "'full'"),
    ("compiler_options(model={v})", "model", "'full'"),
    ("compiler_options(dtype={v})", "dtype", "float"),
    ("compiler_options(platform={v})", "platform", "'cpu'"),
    ("Params(profile={v})", "profile", "'cavity'"),
    ("paper_params(profile={v})", "profile", "'ramp'"),
    ("case_study_params(profile={v})", "profile", "'sine'"),
    ("P.replace(profile={v})", "profile", "'uniform'"),
]
# what each choice is given: a misspelling, another case, an empty name, a number and (where
# None is not the default) None
BAD_CHOICES = ["'fulll'", "'RK4'", "''", "1", "None"]
# arguments where None means "the default" (not a bad choice)
NONE_IS_DEFAULT = {"model": ("compiler_options",), "dtype": ("compiler_options",), "platform": ("compiler_options",)}
# arguments of these names that are not choices: optimize's checkpoint is a file (rule 7 below);
# the plans and results are built by the package, from arguments checked where they were given
NOT_CHOICES = {("optimize_gains", "checkpoint"), ("plan_optimize", "checkpoint")}
BUILT_BY_THE_PACKAGE = {"ClosedForm", "FullState", "ReducedState", "Rollout", "SteadyState", "Twin", "SweepPlan",
                        "SweepResult", "OptimizePlan", "OptimizeResult", "ParetoFront"}

# ------------------------------------------------------------------ rule 2: real numbers
# (call with ``{v}`` where the number goes, the name the message must give, forms that are
# legal there and so not bad). Every public function that takes a number is here; the
# functions that take none are in NO_NUMBERS.
NUMBERS = [
    ("Params(k_e={v})", "k_e", ()),
    ("Params(h={v})", "h", ()),
    ("paper_params(k_k={v})", "k_k", ()),
    ("case_study_params(w_f={v})", "w_f", ()),
    ("P.replace(payload={v})", "payload", ()),
    ("P.replace(sigma_F={v})", "sigma_F", ()),
    ("simulate(P, t_final={v})", "t_final", ()),
    ("simulate(P, dt={v}, t_final=0.05)", "dt", ("None",)),
    ("simulate(P, save_every={v}, t_final=0.05)", "save_every", ("None",)),
    ("sweep(P, {{'k_k': {v}}}, t_final=0.05)", "k_k", ()),
    ("sweep(P, {{'k_k': [1.0, {v}]}}, t_final=0.05)", "k_k", ()),
    ("sweep(P, {{'k_k': [1.0]}}, t_final={v})", "t_final", ()),
    ("sweep(P, {{'k_k': [1.0]}}, dt={v}, t_final=0.05)", "dt", ("None",)),
    ("sweep(P, {{'k_k': [1.0]}}, n_save={v}, t_final=0.05)", "n_save", ()),
    ("sweep(P, {{'k_k': [1.0]}}, chunk_size={v}, t_final=0.05)", "chunk_size", ("None",)),
    ("plan_sweep(P, {{'k_c': {v}}}, t_final=0.05)", "k_c", ()),
    ("optimize_gains(P, C, steps={v}, t_final=0.05)", "steps", ()),
    ("optimize_gains(P, C, steps=1, t_final={v})", "t_final", ()),
    ("optimize_gains(P, C, scenarios={{'k_e': {v}}}, steps=1, t_final=0.05)", "k_e", ()),
    ("optimize_gains(P, C, bounds={{'k_k': ({v}, 1e5)}}, steps=1, t_final=0.05)", "k_k", ()),
    ("optimize_gains(P, C, aggregate='cvar', cvar_alpha={v}, steps=1, t_final=0.05)", "cvar_alpha", ()),
    ("optimize_gains(P.replace(k_k={v}), C, steps=1, t_final=0.05)", "k_k", ()),
    ("plan_optimize(P, C, save_every={v}, t_final=0.05)", "save_every", ("None",)),
    ("plan_optimize(P, C, dt={v}, t_final=0.05)", "dt", ("None",)),
    ("pareto_front(P, {v}, steps=1, t_final=0.05)", "ratios", ()),
    ("pareto_front(P, [1.0], steps=1, t_final={v})", "t_final", ()),
    ("pareto_front(P, [1.0], steps={v}, t_final=0.05)", "steps", ()),
    ("pareto_front(P, [1.0], steps=1, t_start={v}, t_final=0.05)", "t_start", ()),
    ("tracking_cost(w_F={v})", "w_F", ()),
    ("tracking_cost(w_xi={v})", "w_xi", ()),
    ("tracking_cost(w_u={v})", "w_u", ()),
    ("tracking_cost(t_start={v})", "t_start", ()),
    ("tracking_cost(t_end={v})", "t_end", ("None",)),
    ("steady_state(P, h={v})", "h", ("None",)),
    ("steady_state(P, F_bias={v})", "F_bias", ()),
    ("closed_form(P, {v})", "t", ()),
    ("closed_form(P, np.linspace(0.0, 1.0, 5), h={v})", "h", ("None",)),
    ("closed_form(P, np.linspace(0.0, 1.0, 5), xi_init={v})", "xi_init", ("None",)),
    ("contact_margin(P, h={v})", "h", ("None",)),
    ("contact_margin(P, F_bias={v})", "F_bias", ()),
    ("edge_jump(P, h={v})", "h", ("None",)),
    ("peak_rate(P, h={v})", "h", ("None",)),
    ("peak_rate(P, xi_init={v})", "xi_init", ("None",)),
    ("rest_bias(P, {v}, 0.0)", "c_tau_d", ()),
    ("rest_bias(P, 0.2, {v})", "c_n", ()),
    ("rest_bias(P, 0.2, 0.0, iterations={v})", "iterations", ()),
    ("twin(P, t_final={v})", "t_final", ()),
    ("Board(control_period={v})", "control_period", ("None",)),
    ("Board(control_period=1e-3, sensor_period={v})", "sensor_period", ("None",)),
    ("Board(control_period=1e-3, delay={v})", "delay", ()),
    ("modes(P, 'reduced', t_final={v})", "t_final", ()),
    ("max_stable_dt(P, 'reduced', t_final={v})", "t_final", ()),
    ("max_stable_dts([P], 'reduced', t_final={v})", "t_final", ()),
    ("check_workspace(P, {v})", "t_final", ()),
    ("check_workspace(P, 1.0, min_sin={v})", "min_sin", ()),
    ("desired_tangential(P, {v})", "t", ()),
    ("surface(P, {v})", "x", ()),
    ("contact(P, {v})", "d", ()),
    ("combined_force_control(P, {v}, 0.0, 0.0, 0.0)", "F_err", ()),
    ("combined_force_control(P, 0.0, 0.0, 0.0, {v})", "xi_dot", ()),
    ("reduced_normal_rate(P, {v}, 0.0, 0.0, 1.0, 0.0, 0.0)", "F_d", ()),
    ("reduced_normal_rate(P, -10.0, 0.0, 0.0, 1.0, 0.0, {v})", "c_n", ()),
    ("sincos({v})", "x", ()),
    ("settled(R, P, window={v})", "window", ()),
    ("settled(R, P, rtol={v})", "rtol", ()),
    ("rollout_metrics(P, model='reduced', integrator='rk4', dt={v}, n_seg=5, save_every=10)", "dt", ()),
    ("rollout_metrics(P, model='reduced', integrator='rk4', dt=1e-3, n_seg={v}, save_every=10)", "n_seg", ()),
    ("reverse_checkpoint('full', {v}, 1000)", "n_rollouts", ()),
    ("reverse_checkpoint('full', 16, {v})", "n_steps", ()),
    ("use_host_devices({v})", "n", ()),
    ("start_processes(timeout={v})", "timeout", ()),
    ("adam_optimizer({v})", "steps", ()),
    ("adam_optimizer(10, learning_rate={v})", "learning_rate", ()),
]
# the forms of a value that is not a real number
BAD_NUMBERS = ["1+1j", "np.complex128(1.0)", "np.array([1.0 + 1.0j])", "jnp.array(1.0 + 0.0j)", "'1e-3'", "True",
               "np.bool_(True)", "np.array([True, False])", "np.array([1.0], dtype=object)", "np.array(['1'])",
               "b'1'", "None"]
# public callables that take no number (classes are constructed in NUMBERS where they take one)
NO_NUMBERS = {"initial_state", "k_e_hat", "xi_0", "code_version", "compiler_options", "loop_kernels",
              "use_loop_kernels", "default_optimizer", "plan_sweep", "plan_optimize", "Params", "Board",
              "TrackingCost", "Arm", "PlanarTwoLink", "CfcWarning", "InputError", "ProcessLost", "ProcessStopped"}

# --------------------------------------------------- rules 2, 7 and 8: the command line
# (arguments, texts the one line of the refusal must hold); every one exits 2 with one line
# and leaves {out} absent
CLI_REFUSALS = [
    # numbers: complex, boolean, string, list, table, date
    (["simulate", "--set", "k_k=1+1j"], ["k_k"]),
    (["simulate", "--set", "k_k=true"], ["k_k", "number"]),
    (["simulate", "--set", "k_k='24000'"], ["k_k", "number"]),
    (["simulate", "--set", "k_k=[1, 2]"], ["k_k"]),
    (["simulate", "--set", "k_k={a = 1}"], ["k_k"]),
    (["simulate", "--set", "k_k=1979-05-27"], ["k_k"]),
    (["simulate", "--set", "t_final=true"], ["t_final"]),
    (["simulate", "--set", "t_final='1'"], ["t_final"]),
    (["simulate", "--set", "dt=false"], ["dt"]),
    (["simulate", "--set", "dt='1e-3'"], ["dt"]),
    (["simulate", "--set", "seed=1.5"], ["seed"]),
    (["simulate", "--set", "seed=true"], ["seed"]),
    (["simulate", "--set", "seed=-1"], ["seed"]),
    (["simulate", "--set", "seed=9223372036854775808"], ["seed must be below 2**63"]),
    (["simulate", "--set", "control_period='1e-3'"], ["control_period", "number"]),
    (["simulate", "--set", "control_period=true"], ["control_period", "number"]),
    (["simulate", "--set", "sensor_period=1+1j"], ["sensor_period"]),
    (["simulate", "--set", "control_period=1e-3", "--set", "delay=1.5"], ["delay"]),
    (["simulate", "--set", "control_period=1e-3", "--set", "delay=true"], ["delay"]),
    (["simulate", "--set", "dtype=float16"], ["dtype", "float64"]),
    (["simulate", "--set", "dtype=1"], ["dtype"]),
    (["simulate", "--set", "model=1"], ["model"]),
    (["simulate", "--set", "integrator=rk45"], ["integrator", "'rk4'"]),
    (["simulate", "--set", "profile=1"], ["profile"]),
    (["sweep", "--grid", "k_k=a,b"], ["k_k"]),
    (["sweep", "--grid", "k_k=1+1j,2"], ["k_k"]),
    (["sweep", "--grid", "k_k=[true, false]"], ["k_k"]),
    (["sweep", "--grid", "k_k=['1', '2']"], ["k_k"]),
    (["sweep", "--grid", "k_k=1,2", "--set", "n_save=true"], ["n_save"]),
    (["sweep", "--grid", "k_k=1,2", "--set", "n_save=2.5"], ["n_save"]),
    (["optimize", "--set", "optimize.steps=true"], ["steps"]),
    (["optimize", "--set", "optimize.steps=2.5"], ["steps"]),
    (["optimize", "--set", "optimize.w_F='1'"], ["w_F"]),
    (["optimize", "--set", "optimize.w_xi=true"], ["w_xi"]),
    (["optimize", "--set", "optimize.t_start=true"], ["t_start"]),
    (["optimize", "--set", "optimize.aggregate=median"], ["aggregate", "'mean'"]),
    (["optimize", "--set", "optimize.aggregate=1"], ["aggregate"]),
    (["optimize", "--set", "optimize.scenarios={k_e = ['1e7']}"], ["k_e"]),
    (["optimize", "--set", "optimize.scenarios={k_e = [true]}"], ["k_e"]),
    (["optimize", "--set", "optimize.gains=[1]"], ["gains"]),
    (["optimize", "--set", "optimize.gains=['k_k', 'k_k']"], ["gains"]),
    (["optimize", "--set", "optimize.n_keys=true"], ["n_keys"]),
    (["optimize", "--set", "optimize.n_keys=1.5"], ["n_keys"]),
    (["optimize", "--set", "optimize.n_keys=2"], ["n_keys", "no noise"]),
    (["optimize", "--set", "optimize.cvar_alpha=0.5"], ["unknown optimize setting 'cvar_alpha'"]),
    # one line for failures that start outside our code
    (["sweep", "--grid", "k_k=1,2", "--num-processes", "0"], ["--num-processes"]),
    (["sweep", "--grid", "k_k=1,2", "--num-processes", "2", "--process-id", "0", "--coordinator", "localhost:70000"],
     ["port"]),
    (["sweep", "--grid", "k_k=1,2", "--num-processes", "2", "--process-id", "0", "--coordinator", "localhost:x"],
     ["port"]),
    (["sweep", "--grid", "k_k=1,2", "--num-processes", "2", "--process-id", "2", "--coordinator", "localhost:1234"],
     ["--process-id"]),
    (["sweep", "--grid", "k_k=1,2", "--num-processes", "2", "--process-id", "0", "--coordinator", "localhost:1234",
      "--join-timeout", "nan"], ["--join-timeout"]),
    (["sweep", "--grid", "k_k=1,2", "--chunk-size", "0"], ["chunk_size"]),
    # refusals before any write: every scenario diverges, the horizon holds no sample
    (["optimize", "--set", "model=full", "--set", "dt=0.001", "--set", "t_final=0.5"], ["stability bound"]),
    (["optimize", "--set", "optimize.t_start=20", "--set", "t_final=0.5"], ["no saved sample"]),
    (["sweep", "--grid", "k_k=1000:30000:4", "--set", "dt=0.5", "--set", "t_final=0.5"], ["stability bound"]),
    (["simulate", "--set", "c0=0.5", "--set", "model=full"], ["workspace"]),
]

# TOML files: (file text, command, texts the one line must hold)
TOML_REFUSALS = [
    ("[params]\nk_k = true\n", "simulate", ["k_k"]),
    ("[params]\nk_k = '24000'\n", "simulate", ["k_k"]),
    ("[params]\nk_k = 1979-05-27\n", "simulate", ["k_k"]),
    ("[params]\nk_k = [1.0, 2.0]\n", "simulate", ["k_k"]),
    ("[params]\nk_k = {v = 1}\n", "simulate", ["k_k"]),
    ("t_final = true\n", "simulate", ["t_final"]),
    ("t_final = '1'\n", "simulate", ["t_final"]),
    ("dt = '1e-3'\n", "simulate", ["dt"]),
    ("seed = 2.0\n", "simulate", ["seed"]),
    ("dtype = 'float16'\n", "simulate", ["dtype"]),
    ("control_period = '1e-3'\n", "simulate", ["control_period"]),
    ("control_period = 1e-3\ndelay = true\n", "simulate", ["delay"]),
    ("sensor_period = 1e-4\ndelay = 1.5\n", "simulate", ["delay"]),
    ("[board]\ncontrol_period = 1e-3\n", "simulate", ["unknown key 'board'"]),
    ("[grid]\nk_k = ['1', '2']\n", "sweep", ["k_k"]),
    ("[grid]\nk_k = [true, false]\n", "sweep", ["k_k"]),
    ("[grid]\nk_k = 'a:b:c'\n", "sweep", ["k_k"]),
    ("[optimize]\nsteps = true\n", "optimize", ["steps"]),
    ("[optimize]\nw_F = '1'\n", "optimize", ["w_F"]),
    ("[optimize]\nscenarios = {k_e = [true]}\n", "optimize", ["k_e"]),
]

# ------------------------------------------------------------------ rule 7: one line each
# (Python expression, text the InputError's one line must hold)
API_REFUSALS = [
    ("start_processes(timeout='x')", "timeout"),
    ("start_processes(timeout=float('nan'))", "timeout"),
    ("start_processes('localhost:70000', 2, 0)", "port"),
    ("start_processes('localhost:0', 2, 0)", "port"),
    ("start_processes('localhost', 2, 0)", "HOST:PORT"),
    ("start_processes('localhost:1234', 0, 0)", "num_processes"),
    ("start_processes('localhost:1234', 2, 2)", "process_id"),
    ("start_processes('localhost:1234', 2, -1)", "process_id"),
    ("start_processes('localhost:1234', 2, 0, host_devices=0)", "host_devices"),
    ("optimize_gains(P, C, keys=[0, 1], model='reduced', steps=1, t_final=0.05)", "keys"),
    ("plan_optimize(P, C, keys=[0, 1], model='reduced', t_final=0.05)", "keys"),
    ("R.to_xarray(batch_dims='k_k')", "batch_dims"),
    ("R.to_xarray(batch_dims=['k_k'])", "batch_dims"),
    ("R.to_xarray(batch_dims=('t',))", "t"),
    ("sweep(P, {'k_k': ['a', 'b']}, t_final=0.05)", "k_k"),
    ("sweep(P, {'kk': [1.0]}, t_final=0.05)", "'k_k'"),
    ("sweep(P, {'profile': ['step']}, t_final=0.05)", "profile"),
    ("sweep(P, {'k_k': []}, t_final=0.05)", "k_k"),
    ("sweep(P, {'k_k': [[1.0, 2.0]]}, t_final=0.05)", "k_k"),
    ("sweep(P, {}, t_final=0.05)", "grid"),
    ("sweep(P, {'k_k': [1.0]}, t_final=0.05, out=T + '/dangling')", "dangling"),
    ("sweep(P, {'k_k': [1.0]}, t_final=0.05, out=T + '/loop')", "loop"),
    ("sweep(P, {'k_k': [1.0]}, t_final=0.05, key=jax.random.key(0))", "sigma"),
    ("simulate(P, t_final=0.05, key=jax.random.key(0))", "sigma"),
    ("simulate(P.replace(sigma_F=0.1), t_final=0.05)", "board"),
    ("simulate(P, 'full', t_final=0.05, board=Board(control_period=float('inf')))", "control_period"),
    ("Board(control_period=-1e-3)", "control_period"),
    ("Board(control_period=1e-3, delay=-1)", "delay"),
    ("simulate(P, t_final=0.05, board=B)", "full"),
    ("simulate(P, 'full', t_final=0.05, board=1e-3)", "board"),
    ("tracking_cost(t_start=2.0, t_end=1.0)", "t_end"),
    ("optimize_gains(P, C, gains=('kk',), steps=1, t_final=0.05)", "'k_k'"),
    ("optimize_gains(P, C, gains=('k_k', 'k_k'), steps=1, t_final=0.05)", "k_k"),
    ("optimize_gains(P, C, gains=(), steps=1, t_final=0.05)", "gains"),
    ("optimize_gains(P.replace(k_k=0.0), C, steps=1, t_final=0.05)", "k_k"),
    ("pareto_front(P.replace(k_k=0.0), [1.0], steps=1, t_final=0.05)", "k_k"),
    ("optimize_gains(P, C, bounds={'k_k': (1e5, 1e3)}, steps=1, t_final=0.05)", "k_k"),
    ("optimize_gains(P, C, bounds={'k_c': (1.0, 10.0)}, gains=('k_k',), steps=1, t_final=0.05)", "k_c"),
    ("optimize_gains(P, lambda r: 0.0, steps=-1, t_final=0.05)", "steps"),
    ("optimize_gains(P, C, checkpoint=1, steps=1, t_final=0.05)", "checkpoint"),
    ("optimize_gains(P, C, checkpoint=T + '/dangling', steps=1, t_final=0.05)", "dangling"),
    ("optimize_gains(P, C, checkpoint=T, steps=1, t_final=0.05)", "folder"),
    ("optimize_gains(P, C, checkpoint=T + '/no/such/ck.npz', steps=1, t_final=0.05)", "does not exist"),
    ("optimize_gains(P, C, scenarios={'k_e': []}, steps=1, t_final=0.05)", "k_e"),
    ("optimize_gains(P, C, scenarios={'k_e': [1e7, 2e7], 'h': [0.0]}, steps=1, t_final=0.05)", "h"),
    ("settled(jax.vmap(lambda k: simulate(Q.replace(k_k=k), t_final=0.05))(jnp.ones(2)), Q)", "one run"),
    ("SweepResult.load(T + '/missing.npz')", "missing.npz"),
    ("Params(k_k=np.ones(3), k_c=np.ones(4))", "broadcast"),
    ("use_host_devices(0)", "n"),
    ("reverse_checkpoint('full', 0, 1000)", "n_rollouts"),
]

# ------------------------------------------------------------------ rule 6: under tracing
# calls refused eagerly that must be refused with the same message inside jax.jit with the
# parameters closed over; calls on batched parameters (``PB``) must say "batched" and what to do
# (vmap where the function can be vmapped, else what takes a batch)
TRACED_REFUSALS = [
    "simulate(Q.replace(k_k=1e6, k_c=10.0), t_final=0.05, dt=1e-3)",
    "simulate(P.replace(c0=0.5), 'full', t_final=0.1)",
    "simulate(P.replace(c0=0.001), 'full', t_final=0.1)",
    "simulate(P, 'full', t_final=0.01, dt=0.01)",
    "simulate(P, t_final=0.05, model='fulll')",
    "simulate(P, t_final=-1.0)",
    "modes(P, 'fulll')",
    "modes(P.replace(c0=0.5), 'full')",
    "max_stable_dt(P, 'reduced', 'rk45')",
    "max_stable_dt(P.replace(c0=0.5), 'full')",
    "sweep(P, {'k_k': [1.0]}, model='full', dt=0.01, t_final=0.05)",
    "sweep(P.replace(c0=0.5), {'k_k': [1.0]}, model='full', t_final=0.05)",
]
BATCHED_REFUSALS = [
    ("simulate(PB, t_final=0.05)", "vmap"),
    ("simulate(PB, 'full', t_final=0.05)", "vmap"),
    ("modes(PB, 'reduced')", "max_stable_dts"),
    ("max_stable_dt(PB, 'full')", "max_stable_dts"),
    ("sweep(PB, {'k_c': [500.0]}, t_final=0.05)", "grid="),
    ("plan_sweep(PB, {'k_c': [500.0]}, t_final=0.05)", "grid="),
    ("optimize_gains(PB, C, steps=1, t_final=0.05)", "vmap"),
    ("plan_optimize(PB, C, t_final=0.05)", "vmap"),
    ("pareto_front(PB, [1.0], steps=1, t_final=0.05)", "batched"),
]
