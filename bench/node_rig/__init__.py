"""The rig for driving the real node: processes, streams and rooms, shared by the benches and the tests.

- :mod:`.ros_procs`: isolated DDS domains, the environment of a started process, spawned processes
  stopped by pid, the command line of ``reloc_node``, and an in-process rclpy probe that talks to a
  running node as a user would (services, inputs, outputs);
- :mod:`.ros2_tools`: the real ``ros2`` command line and ``tf2_ros``, built from ``../shared``
  into the build tree where the installation has none;
- :mod:`.in_process`: the real ``RelocNode`` inside the calling process, fed CDR bytes without DDS;
- ``stream_frames.py`` (a script started as a process): publishes RGB-D frames and camera_info at
  a fixed rate and writes the ground truth of every published stamp;
- :mod:`.coord_room` and ``double_node.py`` (a script): a room coloured by its own coordinates and
  a stand-in solver that reads poses from those colours, and ``reloc_node`` running with it, for
  driving the node without a trained map.

Imported as ``bench.node_rig`` (the repository root on ``sys.path``); the scripts are started by
path from :data:`.ros_procs.HELPERS`. Test-only pieces (pytest fixtures, a robot's TF tree, the
interface test's processes) stay with the tests; nothing here imports them.
"""
