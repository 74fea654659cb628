"""edgerecon.cluster"""
