def main():
    raise SystemExit("cabbage: CLI not built yet")
