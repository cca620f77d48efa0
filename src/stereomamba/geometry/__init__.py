"""stereomamba.geometry"""
