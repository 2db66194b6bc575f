import os

# Tests never scout the network: every session lists its endpoints on 127.0.0.1.
os.environ.setdefault("CABBAGE_ZENOH_MULTICAST", "false")
