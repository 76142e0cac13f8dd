"""The thread pools of parallel builds."""

import json
import os
import subprocess
import sys

from aatrack_core.threads import cores, shared_cores_env

PROBE = ("import json, numpy; from threadpoolctl import threadpool_info; "
         "print(json.dumps(sorted({l['num_threads'] for l in threadpool_info() if l['internal_api'] == 'openblas'})))")


def test_each_of_the_parallel_jobs_gets_its_share_of_the_cores_for_blas():
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    jobs = cores()  # one core each: the share is one thread
    add = shared_cores_env(jobs, env)
    assert add == {"OPENBLAS_NUM_THREADS": "1"}
    seen = json.loads(subprocess.run([sys.executable, "-c", PROBE], env={**env, **add}, capture_output=True,
                                     text=True, check=True).stdout)
    assert seen == [1]
    assert shared_cores_env(1, env) == {"OPENBLAS_NUM_THREADS": str(cores())}
    assert shared_cores_env(2 * jobs, env) == {"OPENBLAS_NUM_THREADS": "1"}  # never none


def test_a_blas_thread_count_the_user_set_is_kept():
    assert shared_cores_env(2, {"OPENBLAS_NUM_THREADS": "3"}) == {}
