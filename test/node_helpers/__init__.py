"""Test-only pieces around the node rig (``bench/node_rig``): pytest fixtures of a running node
(:mod:`.running`), a robot's TF tree (:mod:`.tf_tree`) and the interface test's server and client
processes (``ipc_server.py``, ``ipc_client.py``, started by path from :data:`HELPERS`)."""

from pathlib import Path

#: the folder of the test-only scripts started as processes
HELPERS = Path(__file__).resolve().parent
