"""Starting and watching whole runs: the plan of processes and links, fcswarm launch and collect,
hardware and emulator start-up, network namespaces, docker-compose files, status and estop.
"""
