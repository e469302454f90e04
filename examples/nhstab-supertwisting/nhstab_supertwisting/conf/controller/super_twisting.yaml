# Super-twisting on the ASMC surfaces (Levant 1993; docs/plugins.md). Not from the thesis.
_target_: super_twisting
alpha1: 3.0
beta1: 2.0
alpha2: 3.0
beta2: 2.0
c1: 3.0
c2: 3.0
