"""One process on the swarm: its Zenoh session and mailbox, liveliness, heartbeats, records, link
health, fault injection and the tie to its launcher.
"""
