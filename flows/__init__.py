"""edgerecon.flows"""
