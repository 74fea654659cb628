"""edgerecon.models"""
