"""Point maps and functional maps: conversion, ZoomOut, the axiomatic baseline, the map's confidence."""
