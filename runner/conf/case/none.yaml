# @package _global_
# No thesis case: plant, controller and IC are whatever the other groups say.
case:
  name: null
