"""worlds/sumo"""
