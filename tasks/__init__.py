"""edgerecon.tasks"""
