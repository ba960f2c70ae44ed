# %% [markdown]
# # A tour of hkmu (runs as a script and in the tests: `python docs/tour.py`)
#
# The shipped machine is the paper's 2PRU-PRS + XY-gantry unit. Everything is SI inside
# (m, rad) and batched over leading axes of poses.

# %%
import numpy as np

import hkmu
from hkmu.statistics.accuracy import accuracy_study
from hkmu.statistics.compensation import compensation_study
from hkmu.statistics.identification import modified_projection_method, projection_method

machine = hkmu.load_machine()
print(machine.name)

# %% [markdown]
# ## Kinematics: the paper's typical pose (psi 10 deg, theta 20 deg, x 0.05, y 0.07, z 0.26 m)

# %%
pose = np.array([np.radians(10), np.radians(20), 0.05, 0.07, 0.26])
ik = hkmu.inverse_kinematics(machine, pose)
print("d1..d5 (m):", np.round(ik.d, 6), "reachable:", bool(ik.reachable))
coords, ok = hkmu.forward_kinematics_parallel(machine, ik.d[:3])
print("platform (x, y, z, psi, theta, phi):", np.round(coords, 9))

# %% [markdown]
# ## The error model: 89 source errors and 5 zero offsets, J is 6 x 94

# %%
model = hkmu.ErrorModel(machine)  # closure="paper"; "lstsq" uses all constraint wrenches
emap = model(pose)
J = emap.paper_order()  # rows dx, dy, dz (m), dpsi, dtheta, dphi (rad) per unit error
k = model.names.index("dpsi_3_1")
print("dpsi_3_1 at its tolerance moves the tool by (um):", np.round(J[:3, k] * model.tolerances[k] * 1e6, 2))

# %% [markdown]
# ## Accuracy over the orientation workspace, exact Gaussian statistics (no sampling)

# %%
acc = accuracy_study(model, "orientation", method="exact", n=7)
s = acc.summary()
print(f"sigma_T mean/max {s['sigma_T_um']['mean']:.1f}/{s['sigma_T_um']['max']:.1f} um;",
      f"parallel module share {100 * s['contributions']['parallel']:.0f}%")

# %% [markdown]
# ## Identification and compensation

# %%
proj = projection_method(model)
mod = modified_projection_method(model, projection=proj)
print("projection:", len(proj.compensable), "compensable; modified:", len(mod.compensable))
comp = compensation_study(model, {"projection": proj, "modified": mod}, "orientation", method="exact", n=7)
for method, row in comp.table().items():
    print(f"{method:10s} residual sigma_T mean {row['sigma_T_um']['mean']:.2f} um")
