"""One process of a two-process campaign fit (``jax.distributed``, CPU collectives over gloo)
for ``tests/test_campaign.py``: ``python _campaign_worker.py PROCESS_ID PORT OUT.json N_FLIGHTS``.

Every process builds the same flights; the campaign's flights are split over both processes'
devices and both run the same host loop. Process 0 writes the result.
"""

import json
import os
import sys

os.environ.setdefault("PARASIM_JAX_CPU_DEVICES", "1")

import jax  # noqa: E402

jax.config.update("jax_cpu_collectives_implementation", "gloo")
pid, port, out, n = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=pid,
                           initialization_timeout=120)

import parasim_jax as ps  # noqa: E402

flights = [ps.make_synthetic_flight(seed=s, duration=10.0)[0] for s in range(n)]
res = ps.fit_campaign(ps.make_campaign(flights), max_iterations=4, progress=False)
if pid == 0:
    with open(out, "w") as fh:
        json.dump({"history": res.history.tolist(), "z_local": res.z_local.tolist(),
                   "se_shared": res.se_shared.tolist(), "n_devices": len(jax.devices()),
                   "n_processes": jax.process_count()}, fh)
jax.distributed.shutdown()
