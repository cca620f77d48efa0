"""stereomamba.data"""
